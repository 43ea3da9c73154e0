"""A batch asked for, checked against the memory the machine has free before it is allocated:
without the check, a batch whose tensors each fit but do not fit together grows until the
kernel's OOM killer ends md with no message (exit 137)."""

from __future__ import annotations

from pathlib import Path

from mdcore.errors import FieldError

MEMINFO = Path("/proc/meminfo")


def host_free_bytes(meminfo: Path = MEMINFO) -> int | None:
    """Bytes the host can still give a process (MemAvailable + SwapFree of /proc/meminfo),
    or None where that file is not Linux's (the check is then skipped)."""
    try:
        lines = meminfo.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    kib = {}
    for line in lines:
        name, _, rest = line.partition(":")
        fields = rest.split()
        if fields and fields[0].isdigit():
            kib[name] = int(fields[0])
    if "MemAvailable" not in kib:
        return None
    return (kib["MemAvailable"] + kib.get("SwapFree", 0)) * 1024


def check_batch_bytes(batch: int, shape_bytes: int, free: int, where: str) -> None:
    """Check that one network call on ``batch`` shapes can fit.

    :param shape_bytes: a lower bound on what one shape adds to a call (the layer outputs
        alive at once), measured at batch 1.
    :param free: bytes ``where`` (``the CPU``, ``cuda:0``) has free.
    :raises FieldError: ``batch`` times ``shape_bytes`` is over ``free``; the message says
        both and the largest batch that could fit.
    """
    need = batch * shape_bytes
    if need <= free:
        return
    raise FieldError(
        "batch",
        batch,
        f"one network call on {batch:,} shapes needs at least {_size(need)} (its layers keep "
        f"{_size(shape_bytes)} a shape alive), over the {_size(free)} {where} has "
        f"free; at most {max(free // shape_bytes, 1):,}",
    )


def _size(count: int) -> str:
    if count >= 2**30:
        return f"{count / 2**30:,.1f} GiB"
    return f"{count / 2**20:,.1f} MiB"
