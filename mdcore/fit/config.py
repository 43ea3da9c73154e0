"""How a shape is fitted: :class:`FitConfig` and its named presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from mdcore.errors import MdError
from mdcore.geometry.tetgrid import DEFAULT_DEFORM_SCALE


@dataclass(frozen=True)
class FitConfig:
    """How a shape is fitted. Defaults chosen by measurement (docs/fitting.md).

    Distances in the losses are measured in lattice steps, so the weights hold at every R.
    """

    init: str = "winding"  # "winding": signs from the source mesh; "random": the paper's
    iters_sdf: int = 60  # pass 1: SDF values and offsets
    iters_offsets: int = 100  # pass 2: offsets only, SDFs frozen to ±1
    lr_sdf: float = 0.05
    lr_deform: float = 0.03
    views: int = 4  # random views per step, drawn from a bank rendered once per shape
    view_bank: int = 24
    image_size: int = 128
    camera_radius: float = 2.5
    camera_fov_deg: float = 30.0
    w_depth: float = 1.0
    w_mask: float = 1.0
    w_chamfer: float = 1.0
    sdf_reg: tuple[float, float] = (0.2, 0.01)  # weight at the first and last step of pass 1
    chamfer_points: int = 4096  # per shape and step
    eval_points: int = 20000  # for the reported chamfer
    deform_scale: float = DEFAULT_DEFORM_SCALE
    seed: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, FitConfig] = {
    "default": FitConfig(),
    "fast": FitConfig(iters_sdf=30, iters_offsets=40, views=2, image_size=96),
    # The paper's recipe: random SDF init, many more steps.
    "paper": FitConfig(init="random", iters_sdf=1000, iters_offsets=1000, image_size=256),
}


def fit_config(preset: str = "default", *, iters: int | None = None, **overrides) -> FitConfig:
    """The preset with ``overrides`` (``None`` values ignored); ``iters`` sets the steps of
    both passes together, split in the preset's proportion."""
    if preset not in PRESETS:
        raise MdError(f"unknown fit preset {preset!r}; known: {', '.join(PRESETS)}")
    config = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
    if config.init not in ("winding", "random"):
        raise MdError(f"unknown --init {config.init!r}; use winding or random")
    if iters is not None:
        first = round(iters * config.iters_sdf / (config.iters_sdf + config.iters_offsets))
        config = replace(config, iters_sdf=first, iters_offsets=iters - first)
    return config
