"""Checkpoints: atomic layout, verified resume, damaged/partial detection, keep-last-K, RNG round trip."""

import json
import random
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from read_vla.training.checkpoint import (
    MANIFEST,
    CheckpointError,
    CheckpointPayload,
    find_resume_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_trainable_state,
    save_checkpoint,
    set_aside_damaged,
    trainable_state_dict,
    verify_checkpoint,
)
from read_vla.training.serialization import load_structure, rng_state, save_structure, set_rng_state
from read_vla.training.signals import StopRequest


class OneProcess:
    is_main_process = True
    process_index = 0

    def wait_for_everyone(self) -> None:
        pass


class TinyNet(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.frozen = torch.nn.Linear(3, 3)
        self.frozen.requires_grad_(False)
        self.head = torch.nn.Linear(3, 2)
        self.norm = torch.nn.BatchNorm1d(2)  # persistent buffers must travel too


def make_state(step: int):
    torch.manual_seed(step)
    net = TinyNet()
    optimizer = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=0.1, betas=(0.8, 0.9))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0 / (s + 1))
    net.train()
    net.norm(net.head(net.frozen(torch.randn(4, 3)))).sum().backward()
    optimizer.step()
    scheduler.step()
    return net, optimizer, scheduler


def save(root: Path, step: int, keep_last: int = 3, written=None, log=print) -> Path:
    net, optimizer, scheduler = make_state(step)
    payload = CheckpointPayload(
        model_state=trainable_state_dict(net),
        optimizer_state=optimizer.state_dict(),
        scheduler_state=scheduler.state_dict(),
        trainer_state={"step": step, "samples_seen": 8 * step},
        config_yaml=f"preset: test\nseed: {step}\n",
        rng_state=rng_state(),
    )
    return save_checkpoint(root, step, payload, OneProcess(), keep_last, written=written, log=log)


def test_round_trip_restores_model_optimizer_scheduler(tmp_path):
    folder = save(tmp_path, 3)
    assert folder.name == "step-00000003"
    assert verify_checkpoint(folder) is None
    names = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert names == {
        "model.safetensors",
        "optimizer.safetensors",
        "scheduler.json",
        "trainer_state.json",
        "config.yaml",
        "rng/rank-00000.safetensors",
        MANIFEST,
    }
    assert not list(tmp_path.glob(".*")), "no temporary folder may remain"
    loaded = load_checkpoint(folder)
    assert loaded.step == 3 and loaded.trainer_state["samples_seen"] == 24
    # The frozen layer is not stored; the trainable head and the BatchNorm statistics are.
    assert not any(k.startswith("frozen.") for k in loaded.model_state)
    assert {"head.weight", "norm.running_mean", "norm.num_batches_tracked"} <= set(loaded.model_state)

    original, optimizer, scheduler = make_state(3)
    fresh, fresh_optimizer, fresh_scheduler = make_state(99)
    fresh.frozen.load_state_dict(original.frozen.state_dict())
    load_trainable_state(fresh, loaded.model_state, str(folder))
    fresh_optimizer.load_state_dict(loaded.optimizer_state)
    fresh_scheduler.load_state_dict(loaded.scheduler_state)
    for (name, a), b in zip(original.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name
    for group_a, group_b in zip(
        optimizer.state_dict()["param_groups"], fresh_optimizer.state_dict()["param_groups"]
    ):
        assert group_a == group_b
    for key, value in optimizer.state_dict()["state"][0].items():
        assert torch.equal(value, fresh_optimizer.state_dict()["state"][0][key]), key
    assert fresh_scheduler.get_last_lr() == scheduler.get_last_lr()
    assert isinstance(fresh_optimizer.param_groups[0]["betas"], tuple)


def test_keep_last_k(tmp_path):
    for step in (1, 2, 3, 4, 5):
        save(tmp_path, step, keep_last=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-00000004", "step-00000005"]


def test_damaged_newest_checkpoint_is_skipped(tmp_path):
    save(tmp_path, 1)
    newest = save(tmp_path, 2)
    weights = newest / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF  # same size, one flipped byte: only the hash catches it
    weights.write_bytes(bytes(data))
    messages = []
    chosen = find_resume_checkpoint(tmp_path, messages.append)
    assert chosen.name == "step-00000001"
    assert messages == [
        f"skipping checkpoint {newest}: model.safetensors does not match its SHA-256 in the manifest (the file is damaged)"
    ]
    with pytest.raises(CheckpointError, match="is not usable: model.safetensors does not match"):
        load_checkpoint(newest)


def test_partial_and_truncated_checkpoints_are_skipped(tmp_path):
    save(tmp_path, 1)
    truncated = save(tmp_path, 2)
    (truncated / "optimizer.safetensors").write_bytes(b"")
    partial = tmp_path / "step-00000003"  # a folder copied without its manifest
    partial.mkdir()
    (partial / "trainer_state.json").write_text('{"step": 3}')
    (tmp_path / ".step-00000004.tmp").mkdir()  # an interrupted save
    messages = []
    assert find_resume_checkpoint(tmp_path, messages.append).name == "step-00000001"
    assert messages[0].endswith("no manifest.json (the save did not finish)")
    assert "optimizer.safetensors has 0 bytes" in messages[1]
    assert find_resume_checkpoint(tmp_path / "missing") is None


def test_load_trainable_state_names_mismatches(tmp_path):
    net = TinyNet()
    state = trainable_state_dict(net)
    with pytest.raises(
        CheckpointError, match="lacks 1 trainable tensors of this model \\(first: head.bias\\)"
    ):
        load_trainable_state(net, {k: v for k, v in state.items() if k != "head.bias"}, "ckpt")
    bad = dict(state, **{"head.weight": torch.zeros(5, 5)})
    with pytest.raises(
        CheckpointError, match="head.weight has shape \\(5, 5\\), the model expects \\(2, 3\\)"
    ):
        load_trainable_state(net, bad, "ckpt")
    with pytest.raises(CheckpointError, match="holds extra.weight, which this model does not have"):
        load_trainable_state(net, dict(state, **{"extra.weight": torch.zeros(1)}), "ckpt")


def test_resaving_a_step_replaces_it(tmp_path):
    first = save(tmp_path, 2)
    again = save(tmp_path, 2)
    assert first == again and verify_checkpoint(again) is None
    assert len(list_checkpoints(tmp_path)) == 1


def test_rng_round_trip(tmp_path):
    # The legacy global NumPy generator is the state being saved, hence its legacy calls.
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002
    torch.manual_seed(3)
    np.random.standard_normal()  # noqa: NPY002 - leaves a cached Gaussian in the state
    save_structure(rng_state(), tmp_path / "rng.safetensors")
    expected = (random.random(), np.random.standard_normal(), torch.rand(3))  # noqa: NPY002
    random.seed(7)
    np.random.seed(7)  # noqa: NPY002
    torch.manual_seed(7)
    set_rng_state(load_structure(tmp_path / "rng.safetensors"))
    again = (random.random(), np.random.standard_normal(), torch.rand(3))  # noqa: NPY002
    assert expected[0] == again[0] and expected[1] == again[1] and torch.equal(expected[2], again[2])


def test_structure_refuses_objects(tmp_path):
    with pytest.raises(TypeError, match="cannot serialise object at 'a.b' without pickle"):
        save_structure({"a": {"b": object()}}, tmp_path / "x.safetensors")
    nested = {"t": (1, 2.5, None), 3: [torch.ones(2)], "s": "x"}
    save_structure(nested, tmp_path / "y.safetensors")
    back = load_structure(tmp_path / "y.safetensors")
    assert back["t"] == (1, 2.5, None) and back["s"] == "x" and torch.equal(back[3][0], torch.ones(2))


def test_stop_request_turns_sigterm_into_a_flag():
    messages = []
    previous = signal.getsignal(signal.SIGTERM)
    with StopRequest(messages.append) as stop:
        assert not stop.requested
        signal.raise_signal(signal.SIGTERM)
        assert stop.requested and stop.signal_name == "SIGTERM"
        # A second Ctrl-C while stopping aborts at once.
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is previous
    assert messages and "saving a checkpoint" in messages[0]


def test_damaged_checkpoints_are_moved_aside_never_deleted(tmp_path):
    for step in (1, 2):
        weights = save(tmp_path, step) / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:-8])  # every checkpoint damaged
    messages = []
    assert find_resume_checkpoint(tmp_path, messages.append) is None
    moved = set_aside_damaged(tmp_path, messages.append)
    assert [p.name for p in moved] == ["step-00000001.damaged", "step-00000002.damaged"]
    assert "moved damaged checkpoint" in messages[-1] and "nothing was deleted" in messages[-1]
    assert list_checkpoints(tmp_path) == []
    # A new run from scratch writes the same step names and rotates its own checkpoints only.
    written: set = set()
    for step in (1, 2, 3, 4):
        save(tmp_path, step, keep_last=2, written=written)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-00000003", "step-00000004"]
    assert (tmp_path / "step-00000001.damaged" / "model.safetensors").is_file()
    assert (tmp_path / "step-00000002.damaged" / "model.safetensors").is_file()


def test_rotation_keeps_checkpoints_of_other_runs(tmp_path):
    save(tmp_path, 1)
    save(tmp_path, 2)
    written: set = set()
    messages = []
    for step in (2, 3, 4):  # resumed at 1: step 2 exists from the earlier run
        save(tmp_path, step, keep_last=2, written=written, log=messages.append)
    assert messages == [
        f"moved checkpoint {tmp_path / 'step-00000002'}, not written by this run, aside to "
        f"{tmp_path / 'step-00000002.replaced'}"
    ]
    names = [p.name for p in list_checkpoints(tmp_path)]
    assert names == ["step-00000001", "step-00000003", "step-00000004"]  # 1 is the earlier run's
    assert verify_checkpoint(tmp_path / "step-00000002.replaced") is None


@pytest.mark.parametrize(
    "core",
    ["trainer_state.json", "scheduler.json", "config.yaml", "model.safetensors", "optimizer.safetensors"],
)
def test_a_manifest_without_a_core_file_is_skipped_for_the_previous_checkpoint(tmp_path, core):
    # The file and its manifest entry are both gone: every listed file still matches, yet the
    # checkpoint cannot resume, so it must be skipped rather than crash later in load_checkpoint.
    save(tmp_path, 1)
    newest = save(tmp_path, 2)
    manifest = json.loads((newest / MANIFEST).read_text())
    del manifest["files"][core]
    (newest / MANIFEST).write_text(json.dumps(manifest))
    (newest / core).unlink()
    if core.endswith(".safetensors"):
        reason = f"{MANIFEST} lists neither {core} nor an engine/ state"
    else:
        reason = f"{MANIFEST} does not list {core}"
    assert verify_checkpoint(newest) == reason
    messages = []
    assert find_resume_checkpoint(tmp_path, messages.append).name == "step-00000001"
    assert messages == [f"skipping checkpoint {newest}: {reason}"]
    with pytest.raises(CheckpointError, match=re.escape(reason)):
        load_checkpoint(newest)
