"""Confidence intervals of the generative metrics: a bootstrap over shapes and point draws.

Two sources of spread are combined. Shapes: a replicate resamples the generated set and the
reference set with replacement, each to its own size. Points: every shape is sampled K
times (K point draws, each with its own distance matrices), and a replicate reads one draw,
picked at random. A replicate only re-indexes matrices computed once
(:func:`mdcore.eval.generative.metrics_of`), so a thousand cost about a second where the
distances took minutes.

The value reported is the mean over the draws of the metric on all shapes; the interval is
the 2.5th to 97.5th percentile of the replicates, moved so that the replicates' median falls
on the value (then clipped to the metric's range, :data:`~mdcore.eval.generative.LIMITS`).
The move: a replicate holds about 63% distinct shapes of each set, and the metrics read the
missing ones as distance. Replicates' MMD comes out a few per cent higher than the value,
and their JSD far higher (at 256 points a shape, by half: a shape drawn twice puts its points
into the same cells twice), so the plain percentiles of JSD miss the value altogether. The
percentiles measure the spread; the value says where it sits. Measured on 60 independent
pairs of 40 + 40 synthetic shapes (docs/eval.md), the moved intervals held the metrics' mean
0.97-1.00 of the time, the plain ones 0.80-0.83 (MMD) and never (JSD).

How a shape drawn twice counts (1-NNA leaves out every copy of the shape it classifies; COV
covers every copy of a covered reference) is in :mod:`mdcore.eval.generative`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mdcore.errors import FieldError, MdError
from mdcore.eval.generative import LIMITS, SetDistances, metrics_of
from mdcore.torch_threads import one_torch_thread

#: the share of the replicates an interval holds: from the 2.5th to the 97.5th percentile
LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A metric's value and the bounds of its :data:`LEVEL` bootstrap interval."""

    value: float
    low: float
    high: float

    def as_dict(self) -> dict[str, float]:
        return {"value": self.value, "low": self.low, "high": self.high}

    def overlaps(self, other: Interval) -> bool:
        return self.low <= other.high and other.low <= self.high

    def scaled(self, factor: float) -> Interval:
        """The same interval in other units (a share as a percentage: 100)."""
        return Interval(factor * self.value, factor * self.low, factor * self.high)


@dataclass(frozen=True)
class Replicate:
    """One bootstrap replicate: a draw and the shapes it resamples (indices, repeats
    allowed)."""

    draw: int
    ref_index: torch.Tensor
    gen_index: torch.Tensor


def replicates(draws: int, n_ref: int, n_gen: int, count: int, seed: int) -> list[Replicate]:
    """``count`` replicates of ``draws`` point draws of ``n_ref`` references and ``n_gen``
    generated shapes, from one generator seeded with ``seed``: the same seed, the same
    replicates.

    :raises FieldError: ``count`` below 1.
    """
    if count < 1:
        raise FieldError("bootstrap", count, "needs at least 1 replicate; 1000 is the default")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        draw = int(rng.integers(draws))
        ref_index = torch.from_numpy(rng.integers(n_ref, size=n_ref))
        gen_index = torch.from_numpy(rng.integers(n_gen, size=n_gen))
        out.append(Replicate(draw, ref_index, gen_index))
    return out


def metric_intervals(
    draws: Sequence[SetDistances],
    count: int,
    seed: int,
    *,
    on_replicate: Callable[[], None] | None = None,
) -> dict[str, Interval]:
    """Each of the seven metrics (the keys of ``GenerativeMetrics.as_dict()``, in their
    reported scales) with its bootstrap interval.

    :param draws: the :class:`SetDistances` of each point draw of the same two sets
        (:func:`mdcore.eval.generative.draw_distances` gives them).
    :param count: how many replicates. :param seed: seeds the replicates' generator.
    :param on_replicate: called after each replicate.
    :raises MdError: no draws, or draws of sets of different sizes.
    :raises FieldError: ``count`` below 1.
    """
    if not draws or len({d.sizes for d in draws}) != 1:
        raise MdError("the intervals need at least one draw, all of the same two sets")
    whole = [metrics_of(d).as_dict() for d in draws]  # every shape once, per draw
    names = list(whole[0])
    values = np.mean([list(m.values()) for m in whole], axis=0)
    n_ref, n_gen = draws[0].sizes
    samples = []
    with one_torch_thread():
        for r in replicates(len(draws), n_ref, n_gen, count, seed):
            metrics = metrics_of(draws[r.draw], r.ref_index, r.gen_index)
            samples.append(list(metrics.as_dict().values()))
            if on_replicate is not None:
                on_replicate()
    samples = np.asarray(samples)
    low, high = percentile_bounds(samples)
    shift = values - np.median(samples, axis=0)  # the replicates' bias: see the module's doc
    top = np.array([LIMITS[name] for name in names])
    low, high = np.clip(low + shift, 0, top), np.clip(high + shift, 0, top)
    return {
        name: Interval(float(v), float(lo), float(hi))
        for name, v, lo, hi in zip(names, values, low, high, strict=True)
    }


def share_interval(flags: Sequence[bool], count: int, seed: int) -> Interval:
    """The share (0..1) of true ``flags`` with its bootstrap interval over them (resampled
    with replacement, ``count`` times, by a generator seeded with ``seed``).

    :raises MdError: no flags. :raises FieldError: ``count`` below 1.
    """
    if len(flags) == 0:
        raise MdError("a share of nothing: there are no shapes to count")
    if count < 1:
        raise FieldError("bootstrap", count, "needs at least 1 replicate; 1000 is the default")
    values = np.asarray(flags, dtype=np.float64)
    rng = np.random.default_rng(seed)
    samples = values[rng.integers(len(values), size=(count, len(values)))].mean(1)
    low, high = percentile_bounds(samples[:, None])
    return Interval(float(values.mean()), float(low[0]), float(high[0]))


def percentile_bounds(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lower and upper :data:`LEVEL` percentiles of each column of ``samples``
    [replicates, metrics] (numpy's linear interpolation between order statistics)."""
    tail = 100 * (1 - LEVEL) / 2
    low, high = np.percentile(samples, [tail, 100 - tail], axis=0)
    return low, high
