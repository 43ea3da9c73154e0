"""The ``gnn`` denoiser plugin: the message-passing network's config with its presets, and
its registration. The network itself (:mod:`md_plugins.denoisers.gnn_network`, which needs
torch) is imported when a model is first built."""

from __future__ import annotations

import dataclasses

from mdcore.diffusion.denoiser import DenoiserConfig
from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred

NAME = "gnn"


@dataclasses.dataclass(frozen=True)
class GNNConfig(DenoiserConfig):
    """Message-passing layout; the field defaults are the ``small`` preset.

    :ivar width: features per vertex.
    :ivar num_blocks: message-passing blocks, i.e. hops of the receptive field.
    :ivar dropout: inside every update MLP.
    """

    width: int = 64
    num_blocks: int = 6
    dropout: float = 0.1

    PRESETS = {
        # the field defaults
        "small": {},
        # CPU tests at R=8..16
        "tiny": dict(width=16, num_blocks=2, dropout=0.0),
    }


@hookimpl
def md_register_denoisers(register) -> None:
    presets = ", ".join(GNNConfig.PRESETS)
    register(
        NAME,
        Deferred("md_plugins.denoisers.gnn_network:GNN", priority=10, config_class=GNNConfig),
        description=f"residual message passing over the grid's edges (presets: {presets})",
    )
