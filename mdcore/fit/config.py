"""How a shape is fitted: :class:`FitConfig` and its named presets."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import ClassVar

from mdcore.config import StrictConfig
from mdcore.errors import FieldError
from mdcore.geometry.tetgrid import DEFAULT_DEFORM_SCALE

#: the views ``md complete --mesh FILE --view K`` takes: K of this many around the shape
ORBIT_VIEWS = 8
ORBIT_ELEVATION_DEG = 20.0

#: the grid resolution at which ``FitConfig.w_normal`` applies unscaled
NORMAL_RESOLUTION = 64


#: the ways a fit's SDF starts (mdcore.fit.initial_sdf)
INITS = ("winding", "random")

#: settings that must be above zero; every other number must not be below it
_POSITIVE = (
    *("views", "view_bank", "image_size", "camera_fov_deg", "chamfer_points", "eval_points"),
    "deform_scale",  # a record of scale 0 is refused at the write, after the fit
)


@dataclass(frozen=True)
class FitConfig(StrictConfig):
    """How a shape is fitted. Defaults chosen by measurement (docs/fitting.md).

    Distances in the losses are measured in lattice steps, so the weights hold at every R.
    Every record keeps the config it was fitted with in its ``fit_config`` metadata
    (:meth:`~mdcore.config.StrictConfig.to_dict`).
    """

    KIND: ClassVar[str] = "fit config"

    init: str = "winding"  # "winding": signs from the source mesh; "random": the paper's
    iters_sdf: int = 60  # pass 1: SDF values (offsets too with offsets_in_pass1)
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
    # pass 2: 1 - (n . n')^2 between each sampled face normal of the fit and the source's at
    # the nearest source sample; it flattens the bumps the depth and chamfer terms leave. The
    # weight holds at R=64 and scales with (R/64)^2 below: a coarse grid cannot follow the
    # source's normals without moving off its surface (docs/fitting.md)
    w_normal: float = 5.0
    # holds each SDF to the sign the views give it (mdcore.fit.carving): without it, signs
    # that no rendered surface change reveals never move, and --init random stalls
    w_sign: float = 1.0
    # The SDF edge regulariser's weight falls from sdf_reg[0] to sdf_reg[1] over the first
    # sdf_reg_steps steps of pass 1 and stays at sdf_reg[1]: tied to the pass length, a long
    # pass spent long at the high weight, which erodes thin parts (docs/fitting.md). A
    # quarter of nvdiffrec's (0.2, 0.01): the term is a mean per shape, and these weights
    # keep the pull the defaults were tuned at (docs/fitting.md, "The regulariser per shape").
    sdf_reg: tuple[float, float] = (0.05, 0.0025)
    sdf_reg_steps: int = 60
    # Offsets optimised in pass 1 compensate wrong signs, which pass 2 then has to undo; off,
    # the signs converge (a 4x longer pass 1 at R=16: 10x worse chamfer on, 1.1x off)
    offsets_in_pass1: bool = False
    chamfer_points: int = 4096  # per shape and step
    eval_points: int = 20000  # for the reported chamfer
    deform_scale: float = DEFAULT_DEFORM_SCALE
    seed: int = 0

    def __post_init__(self) -> None:
        if self.init not in INITS:
            raise FieldError("init", self.init, f"use {' or '.join(INITS)}")
        for f in fields(self):
            value = getattr(self, f.name)
            for number in value if isinstance(value, tuple) else (value,):
                if isinstance(number, bool) or not isinstance(number, int | float):
                    continue
                if not math.isfinite(number):
                    raise FieldError(f.name, value, "must be a finite number")
                if number < 0 or (number == 0 and f.name in _POSITIVE):
                    bound = "above 0" if f.name in _POSITIVE else "0 or more"
                    raise FieldError(f.name, value, f"must be {bound}")

    @property
    def iters(self) -> int:
        """Optimisation steps of both passes."""
        return self.iters_sdf + self.iters_offsets

    def normal_weight(self, resolution: int) -> float:
        """``w_normal`` at grid resolution R: scaled by (R/64)^2 below R=64."""
        return self.w_normal * min(1.0, (resolution / NORMAL_RESOLUTION) ** 2)


PRESETS: dict[str, FitConfig] = {
    "default": FitConfig(),
    "fast": FitConfig(iters_sdf=30, iters_offsets=40, views=2, image_size=96, sdf_reg_steps=30),
    # The paper's recipe: random SDF init, many more steps.
    "paper": FitConfig(init="random", iters_sdf=1000, iters_offsets=1000, image_size=256),
}


def fit_config(preset: str = "default", *, iters: int | None = None, **overrides) -> FitConfig:
    """The preset with ``overrides`` (``None`` values ignored); ``iters`` sets the steps of
    both passes together, split in the preset's proportion.

    :raises FieldError: an unknown preset, a setting out of range.
    """
    if preset not in PRESETS:
        raise FieldError("preset", preset, f"use one of {', '.join(PRESETS)}")
    config = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
    if iters is not None:
        first = round(iters * config.iters_sdf / config.iters)
        config = replace(config, iters_sdf=first, iters_offsets=iters - first)
    return config


def parse_settings(settings: tuple[str, ...] | list[str]) -> dict:
    """``FIELD=VALUE`` strings (``md fit --set``) as FitConfig overrides, each value read as
    its field's type: ``w_normal=2``, ``offsets_in_pass1=true``, ``sdf_reg=0.1,0.005``.

    :raises FieldError: of ``settings``, naming the string that cannot be read.
    """
    defaults = FitConfig()
    known = {f.name for f in fields(FitConfig)}
    overrides = {}
    for pair in settings:
        name, sep, text = pair.partition("=")
        name = name.strip()
        if not sep:
            raise FieldError("settings", pair, "write FIELD=VALUE, e.g. w_normal=2")
        if name not in known:
            raise FieldError(
                "settings", pair, f"no fit setting {name}; known: {', '.join(sorted(known))}"
            )
        overrides[name] = _parse_value(pair, text.strip(), getattr(defaults, name))
    return overrides


def _parse_value(pair: str, text: str, default):
    kind = type(default)
    try:
        if kind is bool:
            if text.lower() not in _BOOLS:
                raise ValueError
            return _BOOLS[text.lower()]
        if kind is tuple:
            return tuple(type(d)(v) for d, v in zip(default, text.split(","), strict=True))
        return kind(text)
    except ValueError:
        expected = f"{len(default)} comma-separated numbers" if kind is tuple else _EXPECTED[kind]
        raise FieldError("settings", pair, f"expected {expected}") from None


_BOOLS = {"true": True, "1": True, "false": False, "0": False}
_EXPECTED = {bool: "true or false", int: "a whole number", float: "a number"}
