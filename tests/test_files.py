"""Written outputs honour the umask: no 0600 files left by temporary files or safetensors."""

import os
import stat

import pytest
import torch
from safetensors.torch import save_file

from read_vla.field import FieldGrid
from read_vla.files import current_umask, honour_umask, temporary_dir
from read_vla.viz.field import plot_field
from tests.recipes.test_training_checkpoint import save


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
