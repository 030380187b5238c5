"""The training loop's small pieces: the C library asked to keep freed memory for reuse."""

from __future__ import annotations

from read_vla.training.runtime import KEEP_FREED_BYTES, keep_freed_memory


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
