"""The training loop's small pieces: the C library asked to keep freed memory for reuse, the
global batch, a GPU launch without a GPU."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from read_vla.training.config import ConfigError
from read_vla.training.runtime import (
    KEEP_FREED_BYTES,
    check_launch_device,
    global_batch_size,
    keep_freed_memory,
)


class FakeLibc:
    def __init__(self, answer: int = 1):
        self.calls, self.answer = [], answer

    def mallopt(self, parameter: int, value: int) -> int:
        self.calls.append((parameter, value))
        return self.answer


def test_both_glibc_thresholds_are_raised_and_a_refusal_is_reported():
    libc = FakeLibc()
    assert keep_freed_memory(libc=libc) is True
    # M_MMAP_THRESHOLD (-3) and M_TRIM_THRESHOLD (-1) of malloc.h, both at 256 MB
    assert libc.calls == [(-3, KEEP_FREED_BYTES), (-1, KEEP_FREED_BYTES)] and KEEP_FREED_BYTES == 2**28
    assert keep_freed_memory(2**20, libc=FakeLibc(answer=0)) is False  # glibc refused the value
    assert keep_freed_memory(libc=object()) is False  # a C library without mallopt


def test_the_real_c_library_accepts_the_setting():
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: the recipes then leave the allocator alone
        assert keep_freed_memory() is False
        return
    assert keep_freed_memory(libc=libc) is True


def test_the_global_batch_is_per_device_times_processes_times_accumulation():
    config = SimpleNamespace(train=SimpleNamespace(per_device_batch_size=3, gradient_accumulation_steps=2))
    assert global_batch_size(config, SimpleNamespace(num_processes=4)) == 24


def test_a_gpu_launch_without_cuda_stops_with_one_line(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setenv("ACCELERATE_USE_CPU", "False")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    with pytest.raises(
        ConfigError, match=r"asks for GPU\(s\) \(CUDA_VISIBLE_DEVICES=0,1, .*recipes/accelerate/cpu.yaml"
    ):
        check_launch_device()
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "-1")  # no GPU asked for: nothing to say
    check_launch_device()
    monkeypatch.setenv("ACCELERATE_USE_CPU", "True")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0")
    check_launch_device()
