"""What the ``md bench`` commands share: CUDA-synchronised timing and the text table."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch


def sync(device: torch.device) -> None:
    """Wait for queued work on ``device`` (a no-op off CUDA) so host clocks measure it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(run: Callable[[], object], device: torch.device, warmup: int, repeats: int) -> float:
    """Median wall time of ``run`` in milliseconds over ``repeats`` calls after ``warmup``."""
    for _ in range(warmup):  # tables, caches, kernel compilation
        run()
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        run()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def text_table(lines: Sequence[Sequence[str]]) -> str:
    """Left-aligned columns two spaces apart; the last column is not padded."""
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]) - 1)]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(line[:-1], widths, strict=True))
        + "  "
        + line[-1]
        for line in lines
    )


@dataclass
class Measured:
    """One row of a bench table: what was measured, the numbers (``None`` until measured),
    and a note (why it was skipped, or a remark)."""

    labels: dict[str, str]
    values: dict[str, float | None] = field(default_factory=dict)
    note: str = ""

    def skip(self, error: Exception) -> Measured:
        self.note = f"skipped: {error}"
        return self

    @property
    def measured(self) -> bool:
        return bool(self.values) and None not in self.values.values()


def measured_table(
    rows: Sequence[Measured],
    formats: dict[str, str],
    remark: tuple[str, Callable[[Measured], str]] = ("note", lambda row: row.note),
) -> str:
    """Labels, then one column per entry of ``formats`` (value name -> format spec), then a
    last column ``remark`` (title, cell); a row not measured shows ``-`` and its note."""
    title, cell = remark
    header = [*rows[0].labels, *formats, title] if rows else []
    lines = [header]
    for row in rows:
        labels = list(row.labels.values())
        if not row.measured:
            lines.append([*labels, *("-" for _ in formats), row.note])
            continue
        cells = [format(row.values[name], spec) for name, spec in formats.items()]
        lines.append([*labels, *cells, cell(row)])
    return text_table(lines)
