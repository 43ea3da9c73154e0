"""The ``unet3d`` denoiser plugin: the U-Net's config with its presets, and its
registration. The network itself (:mod:`md_plugins.denoisers.unet3d_network`, which needs
torch) is imported when a model is first built."""

from __future__ import annotations

import dataclasses

from mdcore.diffusion.denoiser import DenoiserConfig
from mdcore.errors import MdError
from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred

NAME = "unet3d"


@dataclasses.dataclass(frozen=True)
class UNet3DConfig(DenoiserConfig):
    """U-Net layout; the field defaults are the ``small`` preset.

    :ivar width: channels of the first level; level i has ``width * channel_mult[i]``.
    :ivar channel_mult: one multiplier per level, finest first.
    :ivar num_res_blocks: residual blocks per encoder level (the decoder has one more).
    :ivar attn_resolutions: lattice sizes (after padding) whose levels get self-attention.
    :ivar dropout: inside every residual block.
    :ivar num_heads: attention heads; must divide the channels where attention runs.
    :ivar groups: GroupNorm groups; must divide every level's channels.
    """

    width: int = 32
    channel_mult: tuple[int, ...] = (1, 2, 2, 2)
    num_res_blocks: int = 2
    attn_resolutions: tuple[int, ...] = (8,)
    dropout: float = 0.1
    num_heads: int = 4
    groups: int = 8

    PRESETS = {
        # MeshDiffusion at R=64: about 365M parameters
        "paper": dict(
            width=128,
            channel_mult=(1, 1, 2, 4, 4),
            num_res_blocks=3,
            attn_resolutions=(16,),
            dropout=0.1,
            num_heads=1,
            groups=32,
        ),
        # R=32 on a GPU: the field defaults
        "small": {},
        # R=32 sampling on a CPU (1.5M parameters, 6 MB in float32): the bundled model's
        "compact": dict(width=16, channel_mult=(1, 2, 2, 2), num_res_blocks=2),
        # CPU tests at R=8..16
        "tiny": dict(
            width=8,
            channel_mult=(1, 2),
            num_res_blocks=1,
            attn_resolutions=(4,),
            dropout=0.0,
            num_heads=2,
            groups=4,
        ),
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.channel_mult or self.num_res_blocks < 1:
            raise MdError("a U-Net needs at least one level and one res block per level")
        channels = self.level_channels()
        if any(c % self.groups for c in channels):
            raise MdError(
                f"GroupNorm groups={self.groups} must divide every level's channels {channels}; "
                f"change groups or width"
            )

    def level_channels(self) -> list[int]:
        """Channels of each level, finest first."""
        return [self.width * m for m in self.channel_mult]

    def padded_resolution(self, resolution: int) -> int:
        """The lattice size the network runs at: R rounded up to a multiple of
        ``2 ** (levels - 1)``."""
        step = 2 ** (len(self.channel_mult) - 1)
        return -(-resolution // step) * step

    def level_sizes(self, resolution: int) -> list[int]:
        """The lattice size of each level at grid size ``resolution``, finest first."""
        padded = self.padded_resolution(resolution)
        return [padded // 2**i for i in range(len(self.channel_mult))]


@hookimpl
def md_register_denoisers(register) -> None:
    presets = ", ".join(UNet3DConfig.PRESETS)
    register(
        NAME,
        # priority: ``auto`` ranks the U-Net (the paper's network) above the graph net
        Deferred(
            "md_plugins.denoisers.unet3d_network:UNet3D", priority=20, config_class=UNet3DConfig
        ),
        description=f"DDPM U-Net in 3D on the grid's cubic lattice (presets: {presets})",
    )
