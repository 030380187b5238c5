"""Written outputs honour the umask: no 0600 files left by temporary files or safetensors."""

import os
import stat

import pytest
import torch
from safetensors.torch import save_file

from read_vla.field import FieldGrid
from read_vla.files import current_umask, honour_umask, temporary_dir
from read_vla.viz.field import plot_field
from tests.training.test_checkpoint import save


@pytest.fixture(params=[0o022, 0o077])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_outputs_get_the_modes_the_umask_asks_for(umask, tmp_path):
    assert current_umask() == umask
    out = plot_field(torch.rand(2, 80, 64), grid=FieldGrid(), out=tmp_path / "field.png")
    assert mode(out) == 0o666 & ~umask
    checkpoint = save(tmp_path / "checkpoints", 1)
    for path in (checkpoint, checkpoint / "model.safetensors", checkpoint / "rng" / "rank-00000.safetensors"):
        assert mode(path) == (0o777 if path.is_dir() else 0o666) & ~umask, path
    folder = temporary_dir(".x.", tmp_path)
    assert mode(folder) == 0o777 & ~umask
    save_file({"a": torch.zeros(1)}, str(folder / "w.safetensors"))  # safetensors alone writes 0600
    honour_umask(folder)
    assert mode(folder / "w.safetensors") == 0o666 & ~umask


def test_atomic_file_replaces_only_when_the_block_succeeds(tmp_path):
    from read_vla.files import atomic_file, write_text_atomic

    path = write_text_atomic(tmp_path / "out.json", "old\n")
    with pytest.raises(RuntimeError, match="half way"):
        with atomic_file(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("half way")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]  # no staging file left
    with atomic_file(path, fsync=True) as tmp:
        assert tmp.parent == path.parent and not tmp.exists()
        tmp.write_text("new\n")
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_atomic_dir_swaps_the_whole_folder_or_nothing(umask, tmp_path):
    from read_vla.files import atomic_dir

    target = tmp_path / "model"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("1")
        save_file({"w": torch.zeros(2)}, str(tmp / "w.safetensors"))  # safetensors writes 0600
    assert sorted(p.name for p in target.iterdir()) == ["a.txt", "w.safetensors"]
    assert mode(target / "w.safetensors") == 0o666 & ~umask
    assert mode(target) == 0o777 & ~umask
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(target) as tmp:
            (tmp / "b.txt").write_text("2")
            raise KeyboardInterrupt
    assert sorted(p.name for p in target.iterdir()) == ["a.txt", "w.safetensors"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]
    with atomic_dir(target) as tmp:
        (tmp / "c.txt").write_text("3")
    assert sorted(p.name for p in target.iterdir()) == ["c.txt"]
