"""The progress bar of commands that advance by fractions of a shape."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from tqdm import tqdm

#: tqdm's default layout with the count to one decimal: fitting reports partial shapes
_FRACTIONAL = (
    "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total_fmt} [{elapsed}<{remaining}, "
    "{rate_fmt}{postfix}]"
)


@contextmanager
def shape_bar(total: int, desc: str) -> Iterator[tqdm]:
    """A bar over ``total`` shapes that accepts fractional updates; full when the block ends
    normally (the fractions of a batch need not add up exactly)."""
    with tqdm(
        total=total, unit="shape", desc=desc, dynamic_ncols=True, bar_format=_FRACTIONAL
    ) as bar:
        yield bar
        bar.n = total
        bar.refresh()
