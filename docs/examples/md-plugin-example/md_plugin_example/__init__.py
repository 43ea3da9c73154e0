"""An example plugin with two components: a ``vase`` shape family (a closed profile with real
wall thickness, revolved about y, up) and a ``ddim-trailing`` sampler."""

from __future__ import annotations

import numpy as np

from mdcore import hookimpl
from mdcore.diffusion.sampler import SamplerBase


def vase(rng: np.random.Generator):
    """One vase and its parameters.

    :param rng: the only source of randomness, so a seed reproduces the vase.
    :returns: ``(trimesh.Trimesh, params)``; the mesh is closed and outward-wound.
    """
    import trimesh

    height = float(rng.uniform(0.6, 0.9))
    foot = float(rng.uniform(0.10, 0.18))
    belly = float(rng.uniform(0.18, 0.30))
    neck = float(rng.uniform(0.06, 0.12))
    lip = float(rng.uniform(neck, neck + 0.08))
    wall = float(rng.uniform(0.015, 0.03))
    belly_at = float(rng.uniform(0.3, 0.6))

    heights = np.linspace(0.0, 1.0, 24)
    # The outer radius follows a smooth curve through foot, belly, neck and lip.
    knots_z = [0.0, belly_at, 0.85, 1.0]
    knots_r = [foot, belly, neck, lip]
    outer = np.interp(heights, knots_z, knots_r)
    outer = np.convolve(np.pad(outer, 2, mode="edge"), np.ones(5) / 5, mode="valid")
    z = heights * height
    inner = np.maximum(outer - wall, 1e-3)
    above_floor = z > wall
    # Profile in (r, z), counter-clockwise: up the outside, down the inside, across the floor.
    profile = np.concatenate(
        [
            [[0.0, 0.0]],
            np.stack([outer, z], axis=1),
            np.stack([inner[above_floor][::-1], z[above_floor][::-1]], axis=1),
            [[0.0, wall]],
        ]
    )
    mesh = trimesh.creation.revolve(profile, sections=32)
    if mesh.volume < 0:
        mesh.invert()
    mesh.apply_translation([0.0, 0.0, -height / 2])
    # revolve() turns about z; md's shapes stand along +y, as ShapeNet's do.
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    mesh.apply_scale(0.9 / float(np.max(mesh.extents)))
    params = {
        "height": height,
        "foot": foot,
        "belly": belly,
        "neck": neck,
        "lip": lip,
        "wall": wall,
    }
    return mesh, params


@hookimpl
def md_register_shapes(register):
    register("vase", vase, description="revolved vase with a hollow body (example plugin)")


class TrailingDDIM(SamplerBase):
    """Deterministic DDIM (eta 0) on "trailing" timesteps: round(T - i T / n) - 1 for
    i = 0 .. n-1, so the first step starts from the last label, T - 1 (pure noise).

    Built only on md's public sampler base: the schedule, the clipped x0 prediction and the
    step bookkeeping come from :class:`mdcore.diffusion.sampler.SamplerBase`.
    """

    #: its step adds no noise, so md interpolate can use it
    deterministic = True

    def _spaced(self, num_timesteps: int, n: int) -> np.ndarray:
        return np.round(num_timesteps - np.arange(n) * num_timesteps / n).astype(np.int64) - 1

    def step(self, model_output, t, x, *, noise=None, generator=None):
        prev = self.prev_timestep(t)
        abar_prev = self.schedule.alpha_bar(prev)
        x0, eps = self.prediction(x, t, model_output)
        return abar_prev**0.5 * x0 + (1 - abar_prev) ** 0.5 * eps


@hookimpl
def md_register_samplers(register):
    register(
        "ddim-trailing",
        TrailingDDIM,
        description="DDIM on trailing timesteps, from T-1 (example plugin)",
    )
