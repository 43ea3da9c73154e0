"""The DDPM U-Net in 3D, run on the grid's cubic lattice.

``x`` [B, V, 4] is scattered into the R^3 lattice (zeros at cells that hold no vertex) and a
fifth channel marks the real sites, so the convolutions can tell a zero value from a hole.
The volume then goes through the DDPM layout: per level ``num_res_blocks`` residual blocks
(self-attention after each at the sizes in ``attn_resolutions``), a strided-conv downsample
between levels, a middle of res-attention-res, and a mirrored decoder of
``num_res_blocks + 1`` blocks per level, each fed the matching encoder activation. The output
volume is read back at the sites, [B, V, 4].

Any even R works: the lattice is zero-padded at its far end up to a multiple of
``2 ** (levels - 1)`` (``levels = len(channel_mult)``), so every downsample halves it exactly,
and the output is cropped back to R^3 before the gather. Padding cells look like holes
(mask 0), as the cells between BCC sites do.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from md_plugins.denoisers.channels_last import GroupNorm, cuda_channels_last, heads_to_volume
from md_plugins.denoisers.layers import (
    GRID_CHANNELS,
    TimestepEmbedding,
    check_inputs,
    embed_label,
    label_embedding,
    zero_init,
)
from md_plugins.denoisers.unet3d import UNet3DConfig
from md_plugins.denoisers.unet3d_bcc import UNet3DBCCConfig
from mdcore.errors import MdError
from mdcore.geometry.lattice import (
    flat_index,
    from_lattice,
    from_sublattices,
    site_mask,
    sublattice_index,
    to_lattice,
    to_sublattices,
)
from mdcore.geometry.tetgrid import TetGrid


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv twice, the time embedding added in between, plus a skip path."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, cfg: UNet3DConfig) -> None:
        super().__init__()
        self.norm1 = GroupNorm(cfg.groups, c_in)
        self.conv1 = nn.Conv3d(c_in, c_out, 3, padding=1)
        self.emb = nn.Linear(emb_dim, c_out)
        self.norm2 = GroupNorm(cfg.groups, c_out)
        self.dropout = nn.Dropout(cfg.dropout)
        self.conv2 = nn.Conv3d(c_out, c_out, 3, padding=1)
        self.skip = nn.Identity() if c_in == c_out else nn.Conv3d(c_in, c_out, 1)

    def forward(self, h: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """:param h: [B, C_in, D, D, D]. :param emb: [B, E]. :returns: [B, C_out, D, D, D]."""
        y = self.conv1(F.silu(self.norm1(h)))
        y = y + self.emb(F.silu(emb))[:, :, None, None, None]
        y = self.conv2(self.dropout(F.silu(self.norm2(y))))
        return self.skip(h) + y


class SelfAttention(nn.Module):
    """Multi-head self-attention over all cells of a volume, with a residual connection."""

    def __init__(self, channels: int, cfg: UNet3DConfig) -> None:
        super().__init__()
        if channels % cfg.num_heads:
            raise MdError(
                f"num_heads={cfg.num_heads} must divide the {channels} channels where "
                f"attention runs; change num_heads or attn_resolutions"
            )
        self.heads = cfg.num_heads
        self.norm = GroupNorm(cfg.groups, channels)
        self.qkv = nn.Conv3d(channels, 3 * channels, 1)
        self.proj = nn.Conv3d(channels, channels, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """:param h: [B, C, D, D, D]. :returns: the same shape."""
        c = h.shape[1]
        # [B, N, 3C], channels innermost: CUDA's fused attention kernels take only q, k, v
        # whose last dimension has stride 1, and otherwise fall back to unfused math (the
        # profile of a paper-U-Net training step on an H200, 2026-12-20, had no attention
        # kernel in it). A copy from channels-first, a view of a channels-last lattice.
        tokens = self.qkv(self.norm(h)).flatten(2).transpose(1, 2).contiguous()
        heads = tokens.unflatten(2, (3, self.heads, c // self.heads)).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(*heads.unbind(0))  # each [B, heads, N, C / heads]
        return h + self.proj(heads_to_volume(y, h.shape, cuda_channels_last(h)))


class Stage(nn.Module):
    """A residual block, then self-attention where the level asks for it."""

    def __init__(
        self, c_in: int, c_out: int, emb_dim: int, attend: bool, cfg: UNet3DConfig
    ) -> None:
        super().__init__()
        self.res = ResBlock(c_in, c_out, emb_dim, cfg)
        self.attn = SelfAttention(c_out, cfg) if attend else nn.Identity()

    def forward(self, h: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        return self.attn(self.res(h, emb))


class Downsample(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, 3, stride=2, padding=1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.conv(h)


class Upsample(nn.Module):
    """Nearest-neighbour upsampling to the finer level's size, then a convolution."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, 3, padding=1)

    def forward(self, h: torch.Tensor, size: torch.Size) -> torch.Tensor:
        """:param h: [B, C, D, D, D]. :param size: the finer level's (D', D', D'), 2D or
        2D - 1 (a stride-2 convolution rounds odd sizes up). :returns: [B, C, D', D', D']."""
        if tuple(size) == tuple(2 * n for n in h.shape[2:]):
            # a factor, not a size, where it is one: md export turns it into copies
            # (exporters/export.py), which onnxruntime runs faster than a Resize
            return self.conv(F.interpolate(h, scale_factor=2.0, mode="nearest"))
        return self.conv(F.interpolate(h, size=tuple(size), mode="nearest"))


class Level(nn.Module):
    """The stages of one resolution, then the resample to the next (``None`` at the end)."""

    def __init__(self, stages: list[Stage], resample: nn.Module | None) -> None:
        super().__init__()
        self.stages = nn.ModuleList(stages)
        self.resample = resample


class UNet3D(nn.Module):
    """The lattice U-Net denoiser: ``UNet3D(grid, config)``, ``forward(x [B,V,4], t [B])``.

    :param grid: the grid the network denoises; R fixes the lattice and attention placement.
    :param config: a :class:`UNet3DConfig`; ``None`` means the ``small`` preset.
    """

    #: device types whose lattice runs channels-last (NDHWC) with the weights as they are:
    #: oneDNN's 3-D convolutions are fastest so (1.5x per call for ``compact`` at R=32 on a
    #: 2-core CPU); cuDNN's were not (paper preset, R=64, H200: eager sampling 20% and
    #: training 7-10% slower than NCDHW; docs/benchmarks.md). Weights made channels-last
    #: (``model.to(memory_format=torch.channels_last_3d)``, as sampling and compiled training
    #: on CUDA do) take the lattice channels-last on any device, and with it every
    #: activation (:mod:`md_plugins.denoisers.channels_last`). The [B, V, 4] interface is
    #: alike either way.
    channels_last: frozenset[str] = frozenset({"cpu"})
    config_class: type[UNet3DConfig] = UNet3DConfig
    #: channels per cell of the volume the network reads: the values and the site mask
    in_channels = GRID_CHANNELS + 1
    #: channels per cell of the volume it writes
    out_channels = GRID_CHANNELS

    def __init__(self, grid: TetGrid, config: UNet3DConfig | None = None) -> None:
        super().__init__()
        cfg = self.config_class.resolve(config)
        self.grid = grid
        self.config = cfg
        attend = [size in cfg.attn_resolutions for size in cfg.level_sizes(grid.resolution)]
        emb_dim = 4 * cfg.width
        # on the default device, so that `with torch.device(...)` builds the whole network there
        self._register_embedding(grid, torch.get_default_device())
        self.embed_time = TimestepEmbedding(cfg.width, emb_dim)
        self.embed_label = label_embedding(cfg.num_classes, emb_dim)
        self.conv_in = nn.Conv3d(self.in_channels, cfg.width, 3, padding=1)
        self.encoder, skips = _encoder(cfg, emb_dim, attend)
        top = cfg.level_channels()[-1]
        self.middle = nn.ModuleList(
            [Stage(top, top, emb_dim, True, cfg), Stage(top, top, emb_dim, False, cfg)]
        )
        self.decoder = _decoder(cfg, emb_dim, attend, skips)
        self.out = nn.Sequential(
            GroupNorm(cfg.groups, cfg.width),
            nn.SiLU(),
            zero_init(nn.Conv3d(cfg.width, self.out_channels, 3, padding=1)),
        )

    def _register_embedding(self, grid: TetGrid, device: torch.device) -> None:
        self.pad = self.config.padded_resolution(grid.resolution) - grid.resolution
        mask = site_mask(grid, device).to(torch.float32)[None, None]
        self.register_buffer("mask", mask, persistent=False)  # [1, 1, R, R, R]
        # kept, not looked up per call: a compiled forward guards on what it reads
        self.register_buffer("sites", flat_index(grid, device), persistent=False)  # [V]

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, label: torch.Tensor | None = None
    ) -> torch.Tensor:
        """:param x: [B, V, 4] noisy grids. :param t: [B] int64. :param label: [B] int64
        families (:class:`~mdcore.diffusion.denoiser.Denoiser`). :returns: eps [B, V, 4]."""
        check_inputs(self.grid, x, t)
        emb = embed_label(self.embed_time(t), self.embed_label, label)
        skips = self._encode(self._layout(self._volume(x)), emb)
        h = skips[-1]
        for stage in self.middle:
            h = stage(h, emb)
        return self._vertices(self.out(self._decode(h, skips, emb)))

    def _volume(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 5, P, P, P]: the values at their sites, zeros elsewhere, and the site mask."""
        mask = self.mask.expand(x.shape[0], -1, -1, -1, -1)
        values = to_lattice(self.grid, x, self.sites)
        return F.pad(torch.cat([values, mask], dim=1), (0, self.pad) * 3)

    def _vertices(self, h: torch.Tensor) -> torch.Tensor:
        """[B, V, 4] read from the output volume [B, 4, P, P, P] at the sites."""
        r = self.grid.resolution
        return from_lattice(self.grid, h[:, :, :r, :r, :r], self.sites)

    def _layout(self, volume: torch.Tensor) -> torch.Tensor:
        """``volume`` channels-last where the weights or the device want it, else
        channels-first."""
        weights_last = self.conv_in.weight.is_contiguous(memory_format=torch.channels_last_3d)
        if weights_last or volume.device.type in self.channels_last:
            return volume.contiguous(memory_format=torch.channels_last_3d)
        return volume.contiguous()

    def _encode(self, h: torch.Tensor, emb: torch.Tensor) -> list[torch.Tensor]:
        """Every encoder activation the decoder reads, finest first; the last is the coarsest."""
        skips = [self.conv_in(h)]
        for level in self.encoder:
            for stage in level.stages:
                skips.append(stage(skips[-1], emb))
            if level.resample is not None:
                skips.append(level.resample(skips[-1]))
        return skips

    def _decode(
        self, h: torch.Tensor, skips: list[torch.Tensor], emb: torch.Tensor
    ) -> torch.Tensor:
        """Consumes ``skips`` coarsest first; returns [B, width, P, P, P] (the input's size)."""
        for level in self.decoder:
            for stage in level.stages:
                h = stage(torch.cat([h, skips.pop()], dim=1), emb)
            if level.resample is not None:
                h = level.resample(h, skips[-1].shape[2:])
        return h


def _encoder(
    cfg: UNet3DConfig, emb_dim: int, attend: list[bool]
) -> tuple[nn.ModuleList, list[int]]:
    """The encoder levels and the channels of each activation they hand the decoder."""
    channels = cfg.level_channels()
    skips = [cfg.width]
    levels = []
    c = cfg.width
    for i, c_out in enumerate(channels):
        stages = []
        for _ in range(cfg.num_res_blocks):
            stages.append(Stage(c, c_out, emb_dim, attend[i], cfg))
            c = c_out
            skips.append(c)
        last = i == len(channels) - 1
        levels.append(Level(stages, None if last else Downsample(c)))
        if not last:
            skips.append(c)
    return nn.ModuleList(levels), skips


def _decoder(
    cfg: UNet3DConfig, emb_dim: int, attend: list[bool], skips: list[int]
) -> nn.ModuleList:
    """The decoder levels, coarsest first, each stage fed one encoder activation."""
    channels = cfg.level_channels()
    skips = list(skips)
    levels = []
    c = channels[-1]
    for i in reversed(range(len(channels))):
        stages = []
        for _ in range(cfg.num_res_blocks + 1):
            stages.append(Stage(c + skips.pop(), channels[i], emb_dim, attend[i], cfg))
            c = channels[i]
        levels.append(Level(stages, Upsample(c) if i > 0 else None))
    return nn.ModuleList(levels)


class UNet3DBCC(UNet3D):
    """The U-Net on a BCC grid's two sublattices: ``UNet3DBCC(grid, config)``, the same
    ``forward(x [B, V, 4], t [B])``.

    The volume is [B, 8, S, S, S] (:func:`~mdcore.geometry.lattice.to_sublattices`,
    S = R / 2): the even site's four values and the odd site's in every cell, so there is no
    mask to read (only the two corners no tet reaches are empty, zeros like the convolutions'
    own padding). Levels halve S rounding up, so no size needs padding.

    :param grid: a BCC grid.
    :param config: a :class:`UNet3DBCCConfig`; ``None`` means the ``small`` preset.
    """

    config_class = UNet3DBCCConfig
    in_channels = 2 * GRID_CHANNELS
    out_channels = 2 * GRID_CHANNELS

    def _register_embedding(self, grid: TetGrid, device: torch.device) -> None:
        rows = torch.from_numpy(sublattice_index(grid)).to(device)
        self.register_buffer("sites", rows, persistent=False)  # [V]

    def _volume(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 8, S, S, S]: the two sublattices' values stacked as channels."""
        return to_sublattices(self.grid, x, self.sites)

    def _vertices(self, h: torch.Tensor) -> torch.Tensor:
        """[B, V, 4] read from the output volume [B, 8, S, S, S]."""
        return from_sublattices(self.grid, h, self.sites)
