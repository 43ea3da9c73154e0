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


class ShapeBar:
    """A tqdm bar over shapes fed by fractions of a shape (one per optimisation step).

    The fractions are summed here and handed to tqdm in tenths of a shape, never past the
    total: a bar fed per step would redraw hundreds of times per shape, and float sums that
    overshoot the total make tqdm warn about clamping.
    """

    def __init__(self, bar: tqdm) -> None:
        self.bar = bar
        self._exact = 0.0

    def update(self, amount: float) -> None:
        self._exact = min(self._exact + amount, float(self.bar.total))
        shown = round(self._exact, 1)
        if shown > self.bar.n:
            self.bar.update(shown - self.bar.n)

    def set_postfix(self, **values) -> None:
        self.bar.set_postfix(**values)

    def finish(self) -> None:
        self.bar.n = self.bar.total
        self.bar.refresh()


@contextmanager
def shape_bar(total: int, desc: str) -> Iterator[ShapeBar]:
    """A bar over ``total`` shapes that accepts fractional updates; full when the block ends
    normally (the fractions of a batch need not add up exactly)."""
    with tqdm(
        total=total,
        unit="shape",
        desc=desc,
        dynamic_ncols=True,
        bar_format=_FRACTIONAL,
        mininterval=0.5,
    ) as bar:
        shapes = ShapeBar(bar)
        yield shapes
        shapes.finish()
