"""Resumable training checkpoints: atomic, verified, keep-last-K.

Layout of ``<output_dir>/checkpoints/step-00000020/``:

```
model.safetensors        trainable parameters and persistent buffers (the frozen base is not copied)
optimizer.safetensors    the optimizer state (tensors + structure, no pickle)
scheduler.json           the learning-rate scheduler state
trainer_state.json       step, data position, world size, batch sizes
rng/rank-00000.safetensors   Python, NumPy, torch (and CUDA) generator states of each process
config.yaml              the resolved training configuration
engine/                  only under FSDP/DeepSpeed: the engine's own sharded state
manifest.json            written last: every file with its size and SHA-256
```

A checkpoint is written into a hidden temporary folder and renamed into place only after
every file and the manifest are on disk, so a crash never leaves a half checkpoint under
a real name. On resume, a checkpoint whose manifest is missing or whose files do not match
it (truncated, edited, missing) is reported and skipped in favour of the previous one, and
``set_aside_damaged`` renames it to ``step-N.damaged`` so that nothing of it is lost and a
new checkpoint of the same step cannot replace it. The keep-last-K rotation only deletes
complete checkpoints, and with ``written`` only those written by the current run.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
from safetensors.torch import load_file, save_file

from read_vla.files import honour_umask, write_text_atomic

from .serialization import load_structure, save_structure

MANIFEST = "manifest.json"
_NAME = re.compile(r"^step-(\d{8,})$")


class ProcessInfo(Protocol):
    """The bits of ``accelerate.Accelerator`` checkpointing needs (a stand-in works in tests)."""

    is_main_process: bool
    process_index: int

    def wait_for_everyone(self) -> None: ...


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used; the message names the folder and what is wrong."""


def checkpoint_name(step: int) -> str:
    return f"step-{step:08d}"


def checkpoint_step(path: str | Path) -> int | None:
    """The step of a checkpoint folder from its name, or ``None`` when it is not one."""
    match = _NAME.match(Path(path).name)
    return int(match.group(1)) if match else None


# ---------------------------------------------------------------------------- model state
def trainable_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Trainable parameters and persistent buffers of ``model``, detached on CPU.

    The frozen base weights are left out: they are re-read from the base checkpoint when a
    run resumes, so a LoRA checkpoint of the 2B model stays small.
    """
    state = {n: p.detach().cpu().contiguous().clone() for n, p in model.named_parameters() if p.requires_grad}
    persistent = set(model.state_dict().keys())
    for name, buffer in model.named_buffers():
        if name in persistent and name not in state:
            state[name] = buffer.detach().cpu().contiguous().clone()
    return state


def load_trainable_state(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Copy a ``trainable_state_dict`` back into ``model`` (same architecture and trainable set).

    Raises:
        CheckpointError: naming the first missing, unexpected or mis-shaped tensor.
    """
    params = dict(model.named_parameters())
    buffers = dict(model.named_buffers())
    expected = {n for n, p in params.items() if p.requires_grad}
    missing = sorted(expected - set(state))
    if missing:
        raise CheckpointError(
            f"{source} lacks {len(missing)} trainable tensors of this model (first: {missing[0]}); "
            "was it written with a different model configuration?"
        )
    with torch.no_grad():
        for name, tensor in state.items():
            target = params.get(name, buffers.get(name))
            if target is None:
                raise CheckpointError(f"{source} holds {name}, which this model does not have")
            if tuple(target.shape) != tuple(tensor.shape):
                raise CheckpointError(
                    f"{source}: {name} has shape {tuple(tensor.shape)}, the model expects {tuple(target.shape)}"
                )
            target.copy_(tensor.to(device=target.device, dtype=target.dtype))


# ---------------------------------------------------------------------------- writing
def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def _json_text(data) -> str:
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def _write_json(path: Path, data) -> None:
    path.write_text(_json_text(data))


def _write_manifest(folder: Path, step: int) -> None:
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)
    entries = {str(p.relative_to(folder)): {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files}
    write_text_atomic(folder / MANIFEST, _json_text({"step": step, "files": entries}), fsync=True)


@dataclass
class CheckpointPayload:
    """What one process contributes to a checkpoint (only rank 0's model/optimizer are written)."""

    model_state: dict[str, torch.Tensor] | None  # trainable_state_dict; None under a sharded engine
    optimizer_state: dict | None  # optimizer.state_dict(); None under a sharded engine
    scheduler_state: dict  # scheduler.state_dict()
    trainer_state: dict  # step, data position, batch sizes (JSON values)
    config_yaml: str  # the resolved configuration
    rng_state: dict  # serialization.rng_state() of this process


def save_checkpoint(
    root: str | Path,
    step: int,
    payload: CheckpointPayload,
    process: ProcessInfo,
    keep_last: int,
    engine_writer: Callable[[Path], None] | None = None,
    written: set[Path] | None = None,
    log: Callable[[str], None] = print,
) -> Path:
    """Write checkpoint ``step`` under ``root`` atomically and prune to the newest ``keep_last``.

    Every process must call this (it synchronises with ``process.wait_for_everyone``); the
    folder must be on a file system all processes share.

    Args:
        root: the checkpoints folder (``<output_dir>/checkpoints``).
        step: optimizer step the state belongs to.
        payload: this process's states.
        process: rank information and barrier (the ``Accelerator``).
        keep_last: number of complete checkpoints to keep.
        engine_writer: called on every process with ``<tmp>/engine`` to save a sharded
            engine's own state (FSDP, DeepSpeed); ``None`` otherwise.
        written: the checkpoints this run wrote; the new one is added. When given, only
            these are ever deleted or replaced: an older run's folder of the same step is
            moved aside (``step-N.replaced``) and older runs' checkpoints are not pruned.
        log: where moving a folder aside is reported.

    Returns:
        The final checkpoint folder.
    """
    root = Path(root)
    final = root / checkpoint_name(step)
    tmp = root / f".{checkpoint_name(step)}.tmp"
    if process.is_main_process:
        root.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)  # left by a crash during an earlier save of the same step
        (tmp / "rng").mkdir(parents=True)
    process.wait_for_everyone()
    save_structure(payload.rng_state, tmp / "rng" / f"rank-{process.process_index:05d}.safetensors")
    if engine_writer is not None:
        engine_writer(tmp / "engine")
    if process.is_main_process:
        if payload.model_state is not None:
            save_file(payload.model_state, str(tmp / "model.safetensors"), metadata={"format": "pt"})
        if payload.optimizer_state is not None:
            save_structure(payload.optimizer_state, tmp / "optimizer.safetensors")
        _write_json(tmp / "scheduler.json", _jsonable(payload.scheduler_state))
        _write_json(tmp / "trainer_state.json", payload.trainer_state)
        (tmp / "config.yaml").write_text(payload.config_yaml)
    process.wait_for_everyone()
    if process.is_main_process:
        honour_umask(tmp)  # safetensors writes 0600 files
        _write_manifest(tmp, step)
        if final.exists() and written is not None and final not in written:
            aside = _aside_name(final, "replaced")
            os.replace(final, aside)
            log(f"moved checkpoint {final}, not written by this run, aside to {aside}")
        if final.exists():
            # The same step saved twice (a stop signal right at a checkpoint step): replace it.
            stale = root / f".{checkpoint_name(step)}.old"
            shutil.rmtree(stale, ignore_errors=True)
            os.replace(final, stale)
            os.replace(tmp, final)
            shutil.rmtree(stale, ignore_errors=True)
        else:
            os.replace(tmp, final)
        if written is not None:
            written.add(final)
        prune_checkpoints(root, keep_last, deletable=written)
    process.wait_for_everyone()
    return final


def _aside_name(folder: Path, label: str) -> Path:
    """``step-N.<label>``, or ``step-N.<label>-2``, ... when that exists already."""
    aside = folder.with_name(f"{folder.name}.{label}")
    index = 2
    while aside.exists():
        aside = folder.with_name(f"{folder.name}.{label}-{index}")
        index += 1
    return aside


def _jsonable(state: dict) -> dict:
    # LambdaLR stores its lambdas as None (functions are not state); everything else is numbers.
    return {k: list(v) if isinstance(v, tuple) else v for k, v in state.items()}


# ---------------------------------------------------------------------------- finding and checking
def list_checkpoints(root: str | Path) -> list[Path]:
    """Checkpoint folders under ``root``, oldest first (hidden temporary folders excluded)."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [(checkpoint_step(p), p) for p in root.iterdir() if p.is_dir() and checkpoint_step(p) is not None]
    return [p for _, p in sorted(found)]


def verify_checkpoint(folder: str | Path, hashes: bool = True) -> str | None:
    """Why ``folder`` is not a complete checkpoint, or ``None`` when it is.

    Checks the manifest exists and parses, every listed file exists with the listed size and
    (when ``hashes``) SHA-256, and the core files are listed.
    """
    folder = Path(folder)
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        return f"no {MANIFEST} (the save did not finish)"
    try:
        manifest = json.loads(manifest_path.read_text())
        files = manifest["files"]
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        return f"{MANIFEST} is unreadable ({error})"
    for required in ("trainer_state.json", "scheduler.json", "config.yaml"):
        if required not in files:
            return f"{MANIFEST} does not list {required}"
    # The weights and the optimizer live in their files, or in engine/ where FSDP/DeepSpeed save them.
    has_engine = any(name.startswith("engine/") for name in files)
    for required in ("model.safetensors", "optimizer.safetensors"):
        if required not in files and not has_engine:
            return f"{MANIFEST} lists neither {required} nor an engine/ state"
    for name, entry in files.items():
        path = folder / name
        if not path.is_file():
            return f"{name} is missing"
        size = path.stat().st_size
        if size != entry["bytes"]:
            return f"{name} has {size} bytes, the manifest says {entry['bytes']}"
        if hashes and _sha256(path) != entry["sha256"]:
            return f"{name} does not match its SHA-256 in the manifest (the file is damaged)"
    return None


def find_resume_checkpoint(root: str | Path, log: Callable[[str], None] = print) -> Path | None:
    """The newest complete checkpoint under ``root``; damaged ones are reported through ``log``."""
    for folder in reversed(list_checkpoints(root)):
        problem = verify_checkpoint(folder)
        if problem is None:
            return folder
        log(f"skipping checkpoint {folder}: {problem}")
    return None


def set_aside_damaged(root: str | Path, log: Callable[[str], None] = print) -> list[Path]:
    """Rename every damaged or incomplete checkpoint under ``root`` to ``step-N.damaged``.

    Nothing is deleted: the files stay for inspection or repair, out of the way of resume,
    rotation and a new checkpoint of the same step. Call on one process.

    Returns:
        The new folder names.
    """
    moved = []
    for folder in list_checkpoints(root):
        problem = verify_checkpoint(folder)
        if problem is None:
            continue
        aside = _aside_name(folder, "damaged")
        os.replace(folder, aside)
        log(f"moved damaged checkpoint {folder} aside to {aside} ({problem}); nothing was deleted")
        moved.append(aside)
    return moved


def prune_checkpoints(root: str | Path, keep_last: int, deletable: set[Path] | None = None) -> list[Path]:
    """Delete the complete checkpoints older than the ``keep_last`` newest complete ones.

    A damaged or incomplete folder is never deleted (see ``set_aside_damaged``), nor, when
    ``deletable`` is given, any folder outside it (another run's checkpoints).

    Returns:
        The deleted folders.
    """
    folders = list_checkpoints(root)
    complete = [f for f in folders if verify_checkpoint(f, hashes=False) is None]
    if len(complete) <= keep_last:
        return []
    oldest_kept = checkpoint_step(complete[-keep_last])
    deleted = [
        f for f in complete if checkpoint_step(f) < oldest_kept and (deletable is None or f in deletable)
    ]
    for folder in deleted:
        shutil.rmtree(folder, ignore_errors=True)
        if deletable is not None:
            deletable.discard(folder)
    return deleted


# ---------------------------------------------------------------------------- reading
@dataclass
class LoadedCheckpoint:
    """A verified checkpoint read back for one process."""

    path: Path
    step: int
    model_state: dict[str, torch.Tensor] | None
    optimizer_state: dict | None
    scheduler_state: dict
    trainer_state: dict
    config_yaml: str
    rng_state: dict | None  # None when this rank has no file (the world size changed)
    engine_dir: Path | None


def load_checkpoint(folder: str | Path, process_index: int = 0, verify: bool = True) -> LoadedCheckpoint:
    """Read checkpoint ``folder`` (verified against its manifest first, unless ``verify=False``).

    Raises:
        CheckpointError: when the folder is not a complete checkpoint.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"checkpoint {folder} does not exist")
    if verify:
        problem = verify_checkpoint(folder)
        if problem is not None:
            raise CheckpointError(
                f"checkpoint {folder} is not usable: {problem}; resume from another checkpoint "
                "(--resume auto picks the newest complete one)"
            )
    rng_path = folder / "rng" / f"rank-{process_index:05d}.safetensors"
    model_path = folder / "model.safetensors"
    optimizer_path = folder / "optimizer.safetensors"
    engine = folder / "engine"
    trainer_state = json.loads((folder / "trainer_state.json").read_text())
    return LoadedCheckpoint(
        path=folder,
        step=int(trainer_state["step"]),
        model_state=load_file(str(model_path)) if model_path.is_file() else None,
        optimizer_state=load_structure(optimizer_path) if optimizer_path.is_file() else None,
        scheduler_state=json.loads((folder / "scheduler.json").read_text()),
        trainer_state=trainer_state,
        config_yaml=(folder / "config.yaml").read_text(),
        rng_state=load_structure(rng_path) if rng_path.is_file() else None,
        engine_dir=engine if engine.is_dir() else None,
    )
