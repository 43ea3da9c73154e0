"""The batch check against free memory: /proc/meminfo read, the bound and its message."""

from __future__ import annotations

import pytest

from mdcore.errors import FieldError
from mdcore.memory import check_batch_bytes, host_free_bytes


def test_free_host_memory_is_available_memory_and_free_swap(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text(
        "MemTotal:       24000000 kB\nMemFree:          100000 kB\n"
        "MemAvailable:   20000000 kB\nSwapTotal:       2000000 kB\nSwapFree:        1500000 kB\n",
        encoding="ascii",
    )
    assert host_free_bytes(meminfo) == (20_000_000 + 1_500_000) * 1024
    meminfo.write_text("MemTotal: 24000000 kB\n", encoding="ascii")
    assert host_free_bytes(meminfo) is None  # a kernel without MemAvailable: no check
    assert host_free_bytes(tmp_path / "absent") is None
    meminfo.write_bytes(b"\xff\xfe")
    assert host_free_bytes(meminfo) is None


def test_a_batch_over_free_memory_says_what_it_needs_and_the_largest_that_fits():
    mib = 2**20
    check_batch_bytes(64, 10 * mib, 640 * mib, "the CPU")  # exactly what is free: fits
    with pytest.raises(FieldError) as caught:
        check_batch_bytes(2000, 10 * mib, 640 * mib + 5, "cuda:0")
    assert caught.value.field == "batch" and caught.value.value == 2000
    assert caught.value.problem == (
        "one network call on 2,000 shapes needs at least 19.5 GiB (its layers keep 10.0 MiB a "
        "shape alive), over the 640.0 MiB cuda:0 has free; at most 64"
    )
    with pytest.raises(FieldError, match="at most 1$"):
        check_batch_bytes(2, 10 * mib, mib, "the CPU")  # one shape is always tried
