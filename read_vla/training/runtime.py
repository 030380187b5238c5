"""Small pieces of the training loop: the launch's device, the global batch, moving batches,
averaging logged values, timing, sharding rows over processes.

Kept out of the recipe so that ``recipes/train_vla.py`` reads as setup, ``train_step``,
loop and clean-up.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping

import numpy as np
import torch


def check_launch_device() -> None:
    """A launch that asks for a GPU (an Accelerate config with ``gpu_ids``) where CUDA is missing
    stops with one line instead of training on the CPU unasked.

    Raises:
        ConfigError: naming the GPUs asked for and the CPU launch to use instead.
    """
    from read_vla.training.config import ConfigError

    wants_gpu = os.environ.get("ACCELERATE_USE_CPU", "").lower() == "false" and os.environ.get(
        "CUDA_VISIBLE_DEVICES", ""
    ) not in ("", "-1")
    if wants_gpu and not torch.cuda.is_available():
        raise ConfigError(
            f"the launch asks for GPU(s) (CUDA_VISIBLE_DEVICES={os.environ['CUDA_VISIBLE_DEVICES']}, from the "
            "Accelerate config's gpu_ids) but this machine has no usable CUDA GPU (torch.cuda.is_available() "
            "is False); launch with --config_file recipes/accelerate/cpu.yaml to train on the CPU"
        )


def is_sharded(accelerator) -> bool:
    """Whether the weights are sharded over the processes (FSDP or DeepSpeed)."""
    from accelerate.utils import DistributedType

    return accelerator.distributed_type in (DistributedType.FSDP, DistributedType.DEEPSPEED)


def global_batch_size(config, accelerator) -> int:
    """Samples per optimizer step over every process: per device x processes x accumulation."""
    return (
        config.train.per_device_batch_size
        * accelerator.num_processes
        * config.train.gradient_accumulation_steps
    )


def to_device(batch: Mapping, device: torch.device) -> dict:
    """Every tensor of ``batch`` on ``device`` (non-blocking where pinned)."""
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()
    }


class MeanMeter:
    """Running sums of named scalars; ``means`` averages them over processes and resets.

    ``add`` takes detached tensors or floats; nothing is synchronised until ``means``, so
    logging every N steps costs one all-reduce every N steps.
    """

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}

    def add(self, values: Mapping[str, torch.Tensor | float]) -> None:
        for name, value in values.items():
            value = float(value.detach().float().mean()) if isinstance(value, torch.Tensor) else float(value)
            self._sums[name] = self._sums.get(name, 0.0) + value
            self._counts[name] = self._counts.get(name, 0) + 1

    def means(self, accelerator=None) -> dict[str, float]:
        """Means since the last call, averaged over processes when ``accelerator`` has several."""
        names = sorted(self._sums)
        if not names:
            return {}
        local = torch.tensor([self._sums[n] / self._counts[n] for n in names], dtype=torch.float64)
        if accelerator is not None and accelerator.num_processes > 1:
            local = accelerator.reduce(local.to(accelerator.device), reduction="mean").cpu()
        self._sums.clear()
        self._counts.clear()
        return dict(zip(names, local.tolist()))


class Stopwatch:
    """Accumulates wall time of named phases (``with watch("data"): ...``)."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self._name: str | None = None
        self._start = 0.0

    def __call__(self, name: str) -> Stopwatch:
        self._name = name
        return self

    def __enter__(self) -> Stopwatch:
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.totals[self._name] = self.totals.get(self._name, 0.0) + time.perf_counter() - self._start

    def pop(self) -> dict[str, float]:
        """Totals since the last call, then reset."""
        totals, self.totals = self.totals, {}
        return totals


def shard_rows(total: int, num_processes: int, process_index: int) -> list[int]:
    """Rows ``process_index::num_processes`` of ``range(total)``, padded to the same count on every process.

    Every process must run the same number of forward passes (FSDP and DeepSpeed gather
    weights inside each one), so short shards repeat their last row; ``gather_rows`` drops
    the repeats.
    """
    rows = list(range(process_index, total, num_processes))
    width = -(-total // num_processes)
    filler = rows[-1] if rows else 0
    return rows + [filler] * (width - len(rows))


def gather_rows(accelerator, local: np.ndarray, total: int) -> np.ndarray:
    """Reassemble ``(total, ...)`` rows in order from every process's ``shard_rows`` results.

    Args:
        local: this process's ``(ceil(total / world), ...)`` results, in ``shard_rows`` order.
        total: the number of real rows over all processes.
    """
    world = accelerator.num_processes
    if world == 1:
        return local[:total]
    tensor = torch.from_numpy(np.ascontiguousarray(local, dtype=np.float64)).to(accelerator.device)
    gathered = accelerator.gather(tensor).cpu().numpy()  # (world * width, ...)
    width = len(local)
    gathered = gathered.reshape(world, width, *local.shape[1:])
    out = np.zeros((total, *local.shape[1:]), dtype=np.float64)
    for rank in range(world):
        count = len(range(rank, total, world))
        out[rank::world] = gathered[rank, :count]
    return out


# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
KEEP_FREED_BYTES = 256 * 2**20


def keep_freed_memory(threshold: int = KEEP_FREED_BYTES, libc=None) -> bool:
    """Ask glibc's malloc to keep freed memory for reuse instead of handing it back to the system.

    A CPU training step frees and allocates the same large buffers every step. By default glibc
    serves blocks above a threshold with fresh ``mmap``s and trims the heap's top, so each step
    page-faults its buffers in anew (tens of MB a step on the tiny preset). With both
    thresholds at ``threshold`` bytes those blocks stay in the heap and are reused: the tiny
    preset's step measured 0.196-0.197 s against 0.208-0.217 s without (two runs each of
    ``benchmarks/bench_train.py --skip-2b`` with and without ``--keep-freed-memory``). The process keeps up to that much freed memory mapped.

    Returns whether both settings took effect (False where the C library is not glibc).
    """
    import ctypes

    if libc is None:
        try:
            libc = ctypes.CDLL("libc.so.6")
        except OSError:
            return False
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, int(threshold))) and bool(
        mallopt(_M_TRIM_THRESHOLD, int(threshold))
    )
