"""The one generation pipeline: seeds in, grid states and meshes out, torch-free.

A :class:`Pipeline` is built from its components, passed in: a :class:`Predictor` (the
denoiser: a torch network, :func:`mdcore.diffusion.torch_pipeline.from_run`, or an ONNX
session, :meth:`md_exporters.runtime.OnnxModel.pipeline`), a sampler object, an extractor
object and the grid. It owns what every verb shares: the seeds (sample i of a call starts
from and draws from its own seed's stream, so it depends on its seed, sampler and steps
alone), batching, the progress count, and conditioning (replacement for completion, slerped
noise for interpolation, a family with classifier-free guidance). The arithmetic is
:mod:`mdcore.diffusion.generation`'s, on the predictor's own arrays (torch tensors on its
device, or numpy).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from mdcore.diffusion.arrays import Array, SampleStreams
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.generation import grids_to_meshes, sample_grids, seeded_noise
from mdcore.diffusion.guidance import calls_per_step, family_label, guided
from mdcore.diffusion.interpolation import frame_noises, frame_weights
from mdcore.diffusion.loop import check_free_last
from mdcore.diffusion.sampler import Sampler, build_sampler
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid
from mdcore.protocols import Extractor


class Predictor(Protocol):
    """The denoiser a pipeline calls, in its own kind of array.

    A predictor may also have ``check_batch(batch, vertices)``, raising
    :class:`~mdcore.errors.FieldError` for a batch the device cannot hold; the pipeline calls
    it before the first batch of each larger size (the torch predictor measures its network).
    """

    def __call__(self, x: Array, t: Array, label: Array | None = None) -> Array:
        """eps [B, V, 4] predicted from x [B, V, 4] float32 at labels t [B] int64, of the
        families ``label`` [B] int64 (``num_classes``: none), which the pipeline passes only
        for a model of families, and only for a call of a family."""
        ...

    def asarray(self, values: np.ndarray) -> Array:
        """Host numpy values as the predictor's arrays (e.g. a tensor on its device)."""
        ...

    def numpy(self, values: Array) -> np.ndarray:
        """The predictor's arrays back on the host, as numpy."""
        ...


@dataclasses.dataclass(frozen=True, eq=False)
class Sample:
    """One generated shape.

    :ivar index: its position among the seeds of the call.
    :ivar seed: the seed it started from (for an interpolation frame: the nearer end's).
    :ivar x: [V, 4] float32 grid state, SDFs ±1.
    :ivar mesh: its surface, numpy arrays, cleaned as the config says; empty without one.
    :ivar seconds: its share of its batch's wall time.
    :ivar weight: an interpolation frame's weight (0 at the first seed, 1 at the second).
    :ivar family: the family it was generated as; None: no family.
    """

    index: int
    seed: int
    x: np.ndarray
    mesh: Mesh
    seconds: float
    weight: float | None = None
    family: str | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Condition:
    """What every sample of a call is conditioned on by replacement (shape completion).

    :ivar known: [V, 4] float32 grid state, read where ``mask`` holds.
    :ivar mask: [V, 1] (whole vertices) or [V, 4] bool: the known entries.
    :ivar free_last: the first pass's last steps leave the known entries free
        (:func:`~mdcore.diffusion.loop.generate`); refinement holds what that pass left.
    """

    known: np.ndarray
    mask: np.ndarray
    free_last: int = 0


class Pipeline:
    """A denoiser set up to turn seeds into grid states and meshes.

    :param predictor: the denoiser (see :class:`Predictor`).
    :param sampler: the sampler object; the pipeline sets its steps to ``config.steps``.
    :param extractor: the surface extractor, working on the predictor's arrays.
    :param grid: the grid the denoiser was trained on.
    :param deform_scale: lattice steps an offset of 1 moves a vertex (the run's).
    :param config: steps, refinement, clean-up and batch; its ``sampler`` and ``options``
        name the sampler object, for the logs.
    :param about: where the samples come from (the run or export and its training step),
        for the files a verb writes.
    :param families: the families the denoiser was trained on, in label order; empty for an
        unconditional one.
    """

    def __init__(
        self,
        predictor: Predictor,
        sampler: Sampler,
        extractor: Extractor,
        grid: TetGrid,
        *,
        deform_scale: float,
        config: SampleConfig,
        about: Mapping[str, Any] | None = None,
        families: Sequence[str] = (),
    ) -> None:
        sampler.set_timesteps(config.steps)
        self.families = tuple(families)
        self.predictor = predictor
        self.sampler = sampler
        self.extractor = extractor
        self.grid = grid
        self.deform_scale = deform_scale
        self.config = config
        self.about = dict(about or {})
        self._checked_batch = 1

    @classmethod
    def create(
        cls,
        predictor: Predictor,
        grid: TetGrid,
        schedule: NoiseSchedule,
        *,
        sampler: tuple[str, Callable[..., Sampler]],
        extractor: Extractor,
        deform_scale: float,
        config: SampleConfig,
        about: Mapping[str, Any] | None = None,
        families: Sequence[str] = (),
    ) -> Pipeline:
        """A pipeline whose sampler is built here: ``sampler`` is the chosen sampler's name
        and factory, given ``config.options``; the config records the name."""
        name, factory = sampler
        return cls(
            predictor,
            build_sampler(name, factory, schedule, config.options),
            extractor,
            grid,
            deform_scale=deform_scale,
            config=dataclasses.replace(config, sampler=name),
            about=about,
            families=families,
        )

    @property
    def passes(self) -> int:
        """Passes of the sampler per batch: two with refinement."""
        return 2 if self.config.refine else 1

    def total_steps(self, count: int) -> int:
        """Denoiser calls (progress steps) of ``count`` samples."""
        return -(-count // self.config.batch) * self.config.steps * self.passes

    def check_condition(self, condition: Condition) -> None:
        """:raises FieldError: the condition cannot apply to this pipeline's grid and steps
        (a verb calls it before the work that makes the condition)."""
        check_free_last(condition.free_last, self.config.steps)
        if condition.known.shape != (self.grid.num_verts, 4):
            raise FieldError(
                "known",
                list(condition.known.shape),
                f"must be [V, 4] with V = {self.grid.num_verts}, the vertices of {self.grid.key}",
            )

    def generate(
        self,
        seeds: Iterable[int],
        *,
        condition: Condition | None = None,
        family: str | None = None,
        on_step: Callable[[], Any] | None = None,
    ) -> Iterator[Sample]:
        """The samples of ``seeds`` (any iterable: taken a batch at a time), in order, batch
        by batch as they finish.

        :param condition: known entries every sample holds (shape completion).
        :param family: the family every sample is generated as, guided by
            ``config.guidance``; None: no family (the unconditional model).
        :param on_step: called after every denoiser step (a progress bar's update).
        :raises FieldError: at the call, before any work: a condition that cannot apply, a
            family the model does not have.
        """
        if condition is not None:
            self.check_condition(condition)
        predict = self._predict_eps(family)
        return self._samples(seeds, condition, predict, family, on_step)

    def check_family(self, family: str | None) -> int | None:
        """The label of ``family`` (None for no family).

        :raises FieldError: ``family`` is not one of the model's, or a guidance scale other
            than 1 is asked for without a family, which it would not guide (a verb calls it
            before it writes anything)."""
        label = family_label(self.families, family)
        if family is None and self.config.guidance != 1:
            raise FieldError(
                "guidance",
                self.config.guidance,
                "guides the samples of a family; give --family NAME, or leave --guidance out",
            )
        return label

    def _predict_eps(self, family: str | None) -> _Guided:
        """The loop's eps predictor for ``family`` (:func:`~mdcore.diffusion.guidance.guided`)
        and the network rows a sample takes per step."""
        label = self.check_family(family)
        scale = self.config.guidance
        return _Guided(
            guided(self.predictor, label, len(self.families), scale), calls_per_step(label, scale)
        )

    def _samples(
        self,
        seeds: Iterable[int],
        condition: Condition | None,
        predict: _Guided,
        family: str | None,
        on_step: Callable[[], Any] | None,
    ) -> Iterator[Sample]:
        start = 0
        for batch in _batches(seeds, self.config.batch):
            began = time.perf_counter()
            x_T, x_R, streams = seeded_noise(batch, self.grid.num_verts)
            states, meshes = self._finish(
                self._states(x_T, x_R, streams, condition, predict, on_step), batch
            )
            seconds = (time.perf_counter() - began) / len(batch)
            for i, seed in enumerate(batch):
                yield Sample(start + i, seed, states[i], meshes[i], seconds, family=family)
            start += len(batch)

    def interpolate(
        self,
        seeds: Sequence[int],
        frames: int,
        *,
        family: str | None = None,
        on_step: Callable[[], Any] | None = None,
    ) -> Iterator[Sample]:
        """``frames`` shapes from the first seed's sample to the second's: each frame starts
        from the slerp of the two seeds' noises (both passes') and draws from the nearer
        end's stream, so the end frames are :meth:`generate`'s samples of the two seeds
        (of ``family``, as there).

        :raises FieldError: at the call, before any work: not two different seeds, fewer than
            2 frames, a sampler that adds noise at its steps (a frame must be a smooth
            function of its noise: DDIM with eta 0 is), or a family the model does not have.
        """
        if not getattr(self.sampler, "deterministic", False):
            raise FieldError(
                "sampler",
                self.config.sampler,
                "adds noise at its steps; interpolation needs a deterministic sampler "
                "(ddim with eta 0)",
            )
        weights = frame_weights(seeds, frames)
        predict = self._predict_eps(family)
        return self._frames([int(seed) for seed in seeds], weights, predict, family, on_step)

    def _frames(
        self,
        seeds: list[int],
        weights: np.ndarray,
        predict: _Guided,
        family: str | None,
        on_step: Callable[[], Any] | None,
    ) -> Iterator[Sample]:
        nearer = [seeds[0] if w < 0.5 else seeds[1] for w in weights]
        for start in range(0, len(weights), self.config.batch):
            rows = slice(start, start + self.config.batch)
            began = time.perf_counter()
            x_T, x_R = frame_noises(seeds, weights[rows], self.grid.num_verts)
            _, _, streams = seeded_noise(nearer[rows], self.grid.num_verts)
            states, meshes = self._finish(
                self._states(x_T, x_R, streams, None, predict, on_step), nearer[rows]
            )
            seconds = (time.perf_counter() - began) / len(states)
            for i, state in enumerate(states):
                index = start + i
                weight = float(weights[index])
                yield Sample(index, nearer[index], state, meshes[i], seconds, weight, family)

    def states(
        self,
        seeds: Iterable[int],
        *,
        family: str | None = None,
        on_step: Callable[[], Any] | None = None,
    ) -> np.ndarray:
        """The grid states [N, V, 4] (SDFs ±1) of ``seeds`` (of ``family``) without their
        meshes: what :meth:`generate` computes before extraction (:meth:`meshes` does the
        rest)."""
        predict = self._predict_eps(family)
        parts = []
        for batch in _batches(seeds, self.config.batch):
            x_T, x_R, streams = seeded_noise(batch, self.grid.num_verts)
            states = self._states(x_T, x_R, streams, None, predict, on_step)
            parts.append(self.predictor.numpy(states))
        return np.concatenate(parts)

    def meshes(self, x: np.ndarray) -> list[Mesh]:
        """The surfaces of grid states x [B, V, 4] (numpy), cleaned as the config says."""
        return self._to_host(self._extract(self.predictor.asarray(x)))

    def _extract(self, x: Array) -> list[Mesh]:
        return grids_to_meshes(
            self.grid,
            x,
            self.extractor.extract,
            deform_scale=self.deform_scale,
            cleanup=self.config.cleanup,
        )

    def _to_host(self, meshes: Sequence[Mesh]) -> list[Mesh]:
        to_numpy = self.predictor.numpy
        return [Mesh(to_numpy(mesh.verts), to_numpy(mesh.faces)) for mesh in meshes]

    def _finish(self, x: Array, seeds: Sequence[int]) -> tuple[np.ndarray, list[Mesh]]:
        """Grid states x [B, V, 4] (the predictor's arrays) of ``seeds`` on the host, and
        their meshes.

        :raises MdError: a state holds NaN or inf, which only the network can have put there
            (checked once a batch, where the states come to the host anyway)."""
        states = self.predictor.numpy(x)
        bad = ~np.isfinite(states).reshape(len(states), -1).all(axis=1)
        if bad.any():
            which = ", ".join(str(seed) for seed, b in zip(seeds, bad, strict=True) if b)
            raise MdError(
                f"the network returned NaN or inf: the grid states of seed(s) {which} hold "
                "them; check the run's weights (did its training diverge?), or sample in fp32"
            )
        return states, self._to_host(self._extract(x))

    def _states(
        self,
        x_T: np.ndarray,
        x_R: np.ndarray,
        streams: SampleStreams,
        condition: Condition | None,
        predict: _Guided,
        on_step: Callable[[], Any] | None,
    ) -> Array:
        """Grid states [B, V, 4] (SDFs ±1, the predictor's arrays) from the noises x_T and
        x_R [B, V, 4] of the two passes; every draw comes from ``streams``."""
        self._check_batch(len(x_T) * predict.rows)
        asarray = self.predictor.asarray
        held: dict[str, Any] = {}
        if condition is not None:
            # one row per sample: the replacement's forward noising draws per row
            known = np.array(np.broadcast_to(condition.known, x_T.shape), dtype=np.float32)
            held = {
                "known": asarray(known),
                "known_mask": asarray(condition.mask[None]),
                "free_last": condition.free_last,
            }
        return sample_grids(
            predict.eps,
            self.sampler,
            asarray(x_T),
            refine_noise=asarray(x_R) if self.config.refine else None,
            hull=self.grid.hull_vertices(),
            generator=streams,
            progress=on_step,
            **held,
        )

    def _check_batch(self, batch: int) -> None:
        """The predictor's check of ``batch``, once for the largest batch yet: later batches of
        a call are not larger, and memory the first one used stays cached."""
        check = getattr(self.predictor, "check_batch", None)
        if check is not None and batch > self._checked_batch:
            check(batch, self.grid.num_verts)
            self._checked_batch = batch


@dataclasses.dataclass(frozen=True)
class _Guided:
    """A call's eps predictor (:func:`~mdcore.diffusion.guidance.guided`) and the network
    batch rows it runs per sample (2 where guidance runs both terms)."""

    eps: Callable[[Array, Array], Array]
    rows: int


def _batches(seeds: Iterable[int], size: int) -> Iterator[list[int]]:
    """``seeds`` as lists of ``size`` (the last one shorter), taken as they are needed."""
    batch: list[int] = []
    for seed in seeds:
        batch.append(int(seed))
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch
