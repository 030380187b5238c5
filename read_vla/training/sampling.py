"""Deterministic, resumable data order shared by every process.

Training reads one endless stream of sample indices: the concatenation of seeded
permutations of the training split, one per epoch. Starting at stream position ``p0``,
global micro-batch ``g`` is stream positions ``p0 + [g * G, (g + 1) * G)`` with
``G = per_device_batch_size * num_processes``, and process ``r`` takes the ``r``-th slice
of it. Hence:

- the data position of a run is one number, the samples consumed, saved in every
  checkpoint; resuming starts the stream there and sees exactly the samples the
  uninterrupted run would have seen (even with another batch size or world size);
- 2 processes with batch 2 see, step for step, the same samples as 1 process with batch 4
  (or with batch 2 and 2 accumulation steps), which is what makes runs comparable across
  machines.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler


class StreamBatchSampler(Sampler[list[int]]):
    """Yields this process's index lists for global micro-batches 0, 1, ... from ``start_sample``.

    Args:
        num_samples: size of the training split.
        per_device_batch_size: samples per process per micro-batch.
        num_processes: world size.
        process_index: this process's rank.
        seed: seed of the epoch permutations (epoch ``e`` uses ``seed * 100003 + e``).
        start_sample: stream position of the first micro-batch (the resumed data position).
        num_batches: micro-batches to yield (``None``: endless).
    """

    def __init__(
        self,
        num_samples: int,
        per_device_batch_size: int,
        num_processes: int = 1,
        process_index: int = 0,
        seed: int = 0,
        start_sample: int = 0,
        num_batches: int | None = None,
    ) -> None:
        if num_samples < 1:
            raise ValueError("the training split is empty")
        if not 0 <= process_index < num_processes:
            raise ValueError(f"process_index {process_index} outside [0, {num_processes})")
        self.num_samples = num_samples
        self.per_device_batch_size = per_device_batch_size
        self.num_processes = num_processes
        self.process_index = process_index
        self.seed = seed
        self.start_sample = start_sample
        self.num_batches = num_batches
        self._epoch = -1
        self._order = torch.empty(0, dtype=torch.long)

    @property
    def global_batch(self) -> int:
        """Samples per global micro-batch, over all processes."""
        return self.per_device_batch_size * self.num_processes

    def _permutation(self, epoch: int) -> torch.Tensor:
        if epoch != self._epoch:
            generator = torch.Generator().manual_seed(self.seed * 100003 + epoch)
            self._order = torch.randperm(self.num_samples, generator=generator)
            self._epoch = epoch
        return self._order

    def stream(self, begin: int, end: int) -> list[int]:
        """Sample indices at stream positions ``[begin, end)``."""
        out: list[int] = []
        position = begin
        while position < end:
            epoch, offset = divmod(position, self.num_samples)
            take = min(end - position, self.num_samples - offset)
            out.extend(self._permutation(epoch)[offset : offset + take].tolist())
            position += take
        return out

    def micro_batch(self, index: int) -> list[int]:
        """This process's sample indices of global micro-batch ``index``."""
        begin = (
            self.start_sample + index * self.global_batch + self.process_index * self.per_device_batch_size
        )
        return self.stream(begin, begin + self.per_device_batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        index = 0
        while self.num_batches is None or index < self.num_batches:
            yield self.micro_batch(index)
            index += 1

    def __len__(self) -> int:
        if self.num_batches is None:
            raise TypeError("an endless StreamBatchSampler has no length")
        return self.num_batches
