"""The ``unet3d-bcc`` denoiser plugin: the U-Net run on the BCC grid's two sublattices.

The BCC grid holds a vertex in one cell of four of its R^3 lattice, so ``unet3d`` spends
three quarters of every layer on empty cells. This U-Net sees the grid as its two cubic
sublattices (all-even and all-odd sites) stacked as channels, [B, 8, S, S, S] with
S = R / 2: every cell a vertex, an eighth of the cells. Its config has ``unet3d``'s fields
and presets (the same widths, at about an eighth of the cost); its levels halve S rounding
up, so any R works without padding. The network is
:class:`md_plugins.denoisers.unet3d_network.UNet3DBCC`, imported when first built.
"""

from __future__ import annotations

import dataclasses

from md_plugins.denoisers.unet3d import UNet3DConfig
from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred

NAME = "unet3d-bcc"


@dataclasses.dataclass(frozen=True)
class UNet3DBCCConfig(UNet3DConfig):
    """:class:`UNet3DConfig`'s fields and presets, and ``compact-wide``; ``attn_resolutions``
    name sublattice sizes (at R=32 the levels are 16, 8, 4, 2)."""

    PRESETS = {
        **UNet3DConfig.PRESETS,
        # what unet3d's compact costs a training step at R=24 on a CPU (docs/training.md):
        # the same width holds an eighth of the cells, so an eighth of the features a vertex
        "compact-wide": dict(width=48, channel_mult=(1, 2, 2, 2), num_res_blocks=2),
    }

    def level_sizes(self, resolution: int) -> list[int]:
        """The sublattice size of each level at grid size ``resolution``, finest first: R / 2
        halved per level, rounding up (a stride-2 convolution's output size)."""
        sizes = [-(-resolution // 2)]
        for _ in self.channel_mult[1:]:
            sizes.append(-(-sizes[-1] // 2))
        return sizes


@hookimpl
def md_register_denoisers(register) -> None:
    presets = ", ".join(UNet3DBCCConfig.PRESETS)
    register(
        NAME,
        Deferred(
            "md_plugins.denoisers.unet3d_network:UNet3DBCC",
            priority=15,
            config_class=UNet3DBCCConfig,
        ),
        description=f"the U-Net on the BCC grid's two sublattices, every cell a vertex "
        f"(presets: {presets})",
    )
