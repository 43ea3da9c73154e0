"""How md samples: :class:`SampleConfig`, the one source of every sampling default (the verbs'
``--help`` and the runtime's read it), torch-free."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self

from mdcore.config import StrictConfig
from mdcore.errors import FieldError, MdError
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
    """

    KIND: ClassVar[str] = "sampling config"
    #: named settings: ``demo`` is what ``md demo`` samples with (a minute on a laptop CPU)
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {"default": {}, "demo": {"steps": 30}}

    sampler: str = "auto"
    steps: int = 100
    options: dict[str, Any] = dataclasses.field(default_factory=dict)
    refine: bool = True
    cleanup: CleanupConfig | None = SAMPLE_CLEANUP
    batch: int = 8

    def __post_init__(self) -> None:
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or self.batch < 1:
            raise FieldError("batch", self.batch, "must be an integer of at least 1")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> Self:
        """The preset ``name`` with some fields replaced, e.g. ``preset("demo", batch=4)``."""
        if name not in cls.PRESETS:
            raise MdError(f"unknown sampling preset {name!r}; known: {', '.join(cls.PRESETS)}")
        return dataclasses.replace(cls(**cls.PRESETS[name]), **overrides)
