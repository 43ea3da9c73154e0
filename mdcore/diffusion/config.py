"""How md samples: :class:`SampleConfig`, the one source of every sampling default (the verbs'
``--help`` and the runtime's read it), torch-free."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from mdcore.config import StrictConfig
from mdcore.errors import FieldError
from mdcore.geometry.cleanup import SAMPLE_CLEANUP, CleanupConfig

#: the largest seed a sample takes: sample i of a run draws from seed + i, which a
#: numpy.random.default_rng takes, as torch generators take an int64
MAX_SEED = 2**32 - 1


@dataclasses.dataclass(frozen=True)
class SampleConfig(StrictConfig):
    """What a generation pipeline does with each batch of seeds.

    :ivar sampler: a registered sampler, or ``auto`` (the registered samplers' first choice);
        ``options`` go to its factory (DDIM's ``eta``).
    :ivar steps: sampling steps of each pass (refinement runs a second pass); the sampler
        checks them against the schedule when the pipeline is built.
    :ivar refine: regenerate the offsets with the rounded SDFs held fixed.
    :ivar cleanup: remove small parts and smooth the meshes; ``None``: raw extraction.
    :ivar batch: samples per network call; a sample does not depend on it.
    :ivar guidance: classifier-free guidance scale of a family's samples
        (:mod:`mdcore.diffusion.guidance`): 0 the unconditional model, 1 the family's (one
        network call a step), more pushes further toward the family (two).
    """

    KIND: ClassVar[str] = "sampling config"

    # the defaults (auto: DPM-Solver++, 10 steps, one pass, small parts removed) are the
    # cheapest setting within noise of the paper's DDIM 100 + refinement on the benchmark
    # (docs/generation.md, "Few steps")
    sampler: str = "auto"
    steps: int = 10
    options: dict[str, Any] = dataclasses.field(default_factory=dict)
    refine: bool = False
    cleanup: CleanupConfig | None = SAMPLE_CLEANUP
    batch: int = 8
    guidance: float = 1.0

    def __post_init__(self) -> None:
        if not self.guidance >= 0:
            raise FieldError("guidance", self.guidance, "must be 0 (unconditional) or more")
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or self.batch < 1:
            raise FieldError("batch", self.batch, "must be an integer of at least 1")
