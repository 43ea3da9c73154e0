"""The built-in denoisers: shapes, grid wiring, timestep use, configs, size, ONNX parity."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
import torch
import torch.nn.functional as F
from scipy.sparse.csgraph import shortest_path
from torch import nn

import mdcore
from md_plugins.denoisers import gnn, unet3d, unet3d_bcc
from md_plugins.denoisers.gnn import GNNConfig
from md_plugins.denoisers.gnn_network import GNN
from md_plugins.denoisers.unet3d import UNet3DConfig
from md_plugins.denoisers.unet3d_bcc import UNet3DBCCConfig
from md_plugins.denoisers.unet3d_network import SelfAttention, UNet3D, UNet3DBCC
from md_plugins.grids.bcc import bcc_grid
from mdcore.diffusion.denoiser import Denoiser, DenoiserFactory
from mdcore.errors import MdError
from mdcore.geometry.lattice import site_mask

DENOISERS = [UNet3D, UNet3DBCC, GNN]
CONFIGS = [UNet3DConfig, UNet3DBCCConfig, GNNConfig]
CONFIG_OF = dict(zip(DENOISERS, CONFIGS, strict=True))
NAME_OF = {UNet3D: "unet3d", UNet3DBCC: "unet3d-bcc", GNN: "gnn"}
UNETS = [UNet3D, UNet3DBCC]


def tiny(cls, grid, **overrides) -> nn.Module:
    """The ``tiny`` preset in eval mode, its output layer re-drawn so outputs are not zero."""
    torch.manual_seed(0)
    model = cls(grid, CONFIG_OF[cls].preset("tiny", **overrides)).eval()
    randomise_output(model)
    return model


def randomise_output(model: nn.Module) -> None:
    last = model.out[-1]
    nn.init.normal_(last.weight, std=0.1)
    nn.init.normal_(last.bias, std=0.1)


def vertex_change(model: nn.Module, grid, v: int) -> np.ndarray:
    """[V] how much each vertex's output moves when the input at vertex ``v`` moves (float64,
    so that outputs which cannot see ``v`` stay bit-identical)."""
    model = model.double()
    x = torch.randn(1, grid.num_verts, 4, generator=torch.Generator().manual_seed(1)).double()
    moved = x.clone()
    moved[0, v] += 1.0
    t = torch.tensor([17])
    with torch.no_grad():
        change = model(moved, t) - model(x, t)
    return change.abs().sum(-1)[0].numpy()


def hops_from(grid, v: int) -> np.ndarray:
    """[V] edge hops from vertex ``v`` to every vertex."""
    a, b = grid.edges.T
    ones = np.ones(len(a))
    adjacency = sp.coo_matrix((ones, (a, b)), shape=(grid.num_verts,) * 2)
    return shortest_path(adjacency, directed=False, unweighted=True, indices=v)


def central_vertex(grid) -> int:
    return int(np.abs(grid.lattice_index - grid.resolution // 2).sum(1).argmin())


# shapes and inputs -------------------------------------------------------------------------


@pytest.mark.parametrize("cls", DENOISERS)
@pytest.mark.parametrize("r", [8, 16])
def test_maps_grid_values_to_grid_values(cls, r):
    grid = bcc_grid(r)
    torch.manual_seed(0)
    fresh = cls(grid, CONFIG_OF[cls].preset("tiny")).eval()
    x = torch.randn(2, grid.num_verts, 4)
    t = torch.tensor([0, 999])
    with torch.no_grad():
        assert torch.count_nonzero(fresh(x, t)) == 0  # zero-initialised output layer
        randomise_output(fresh)
        eps = fresh(x, t)
    assert eps.shape == (2, grid.num_verts, 4) and eps.dtype == torch.float32
    assert torch.isfinite(eps).all()
    assert eps.std() > 1e-3


def test_unet_pads_a_lattice_that_does_not_halve_evenly():
    grid = bcc_grid(10)  # three levels need a multiple of 4
    model = tiny(UNet3D, grid, channel_mult=(1, 2, 2))
    assert model.pad == 2
    with torch.no_grad():
        eps = model(torch.randn(3, grid.num_verts, 4), torch.tensor([1, 2, 3]))
    assert eps.shape == (3, grid.num_verts, 4) and torch.isfinite(eps).all()


UNET_LAYOUTS = [(8, {}), (10, {"channel_mult": (1, 2, 2)})]


@pytest.mark.parametrize(("r", "overrides"), UNET_LAYOUTS)
def test_unet_sees_values_at_sites_zeros_elsewhere_and_the_mask(r, overrides):
    grid = bcc_grid(r)
    model = tiny(UNet3D, grid, **overrides)
    seen = []
    model.conv_in.register_forward_pre_hook(lambda _, args: seen.append(args[0]))
    x = torch.randn(2, grid.num_verts, 4)
    with torch.no_grad():
        model(x, torch.tensor([5, 6]))
    (lattice,) = seen
    p = r + model.pad
    assert lattice.shape == (2, 5, p, p, p)
    mask = torch.zeros(p, p, p, dtype=torch.bool)
    mask[:r, :r, :r] = site_mask(grid)
    i, j, k = torch.as_tensor(grid.lattice_index).T
    assert torch.equal(lattice[:, :4, i, j, k], x.transpose(1, 2))
    assert torch.count_nonzero(lattice[:, :4, ~mask]) == 0  # holes and padding carry nothing
    assert torch.equal(lattice[:, 4], mask.expand(2, -1, -1, -1).float())


class LatticeCoordinates(nn.Module):
    """Stands in for the output head: channels 0..2 of cell (i, j, k) hold i, j and k."""

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        axes = [torch.arange(n, dtype=h.dtype) for n in h.shape[2:]]
        ijk = torch.stack(torch.meshgrid(*axes, indexing="ij"))
        volume = torch.cat([ijk, torch.zeros_like(ijk[:1])])
        return volume.expand(h.shape[0], -1, -1, -1, -1)


@pytest.mark.parametrize(("r", "overrides"), UNET_LAYOUTS)
def test_unet_reads_each_vertex_output_at_its_own_site(r, overrides):
    grid = bcc_grid(r)
    model = tiny(UNet3D, grid, **overrides)
    model.out = LatticeCoordinates()
    with torch.no_grad():
        eps = model(torch.randn(2, grid.num_verts, 4), torch.tensor([5, 6]))
    expected = torch.as_tensor(grid.lattice_index, dtype=torch.float32)
    assert torch.equal(eps[:, :, :3], expected.expand(2, -1, -1))


@pytest.mark.parametrize("r", [8, 10, 24])
def test_bcc_unet_sees_both_sublattices_in_every_cell_without_padding(r):
    grid = bcc_grid(r)
    model = tiny(UNet3DBCC, grid, channel_mult=(1, 2, 2))  # at R=10: levels 5, 3, 2
    seen = []
    model.conv_in.register_forward_pre_hook(lambda _, args: seen.append(args[0]))
    x = torch.randn(2, grid.num_verts, 4)
    with torch.no_grad():
        eps = model(x, torch.tensor([5, 6]))
    (volume,) = seen
    s = r // 2
    assert volume.shape == (2, 8, s, s, s)
    assert model.config.level_sizes(r) == [s, -(-s // 2), -(-s // 4)]
    i, j, k = torch.as_tensor(grid.lattice_index // 2).T
    odd = torch.as_tensor(grid.lattice_index[:, 0] % 2 == 1)
    assert torch.equal(volume[:, :4, i[~odd], j[~odd], k[~odd]], x[:, ~odd].transpose(1, 2))
    assert torch.equal(volume[:, 4:, i[odd], j[odd], k[odd]], x[:, odd].transpose(1, 2))
    assert eps.shape == x.shape and torch.isfinite(eps).all()


class StackedCoordinates(LatticeCoordinates):
    """Channels 0..3 of cell (a, b, c) hold (a, b, c, 0), channels 4..7 the same plus 100."""

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        cells = super().forward(h)
        return torch.cat([cells, cells + 100], dim=1)


def test_bcc_unet_reads_each_vertex_output_from_its_own_cell_and_sublattice():
    grid = bcc_grid(10)
    model = tiny(UNet3DBCC, grid)
    model.out = StackedCoordinates()
    with torch.no_grad():
        eps = model(torch.randn(2, grid.num_verts, 4), torch.tensor([5, 6]))
    odd = torch.as_tensor(grid.lattice_index[:, 0] % 2 == 1)
    cells = torch.as_tensor(grid.lattice_index // 2, dtype=torch.float32)
    assert torch.equal(eps[0, :, :3], cells + 100 * odd[:, None])
    assert torch.equal(eps[0, :, 3], 100.0 * odd)


@pytest.mark.parametrize("cls", DENOISERS)
def test_rejects_values_of_another_grid_or_badly_shaped_timesteps(cls):
    grid = bcc_grid(8)
    model = tiny(cls, grid)
    with pytest.raises(MdError, match=f"grid bcc-8 has {grid.num_verts} vertices"):
        model(torch.randn(1, bcc_grid(16).num_verts, 4), torch.tensor([1]))
    with pytest.raises(MdError, match=r"\[1, 126, 3\]"):
        model(torch.randn(1, grid.num_verts, 3), torch.tensor([1]))
    with pytest.raises(MdError, match="one timestep per sample"):
        model(torch.randn(2, grid.num_verts, 4), torch.tensor([1]))


# grid wiring -------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", DENOISERS)
def test_a_change_at_a_vertex_reaches_its_edge_neighbours(cls):
    grid = bcc_grid(16)
    v = central_vertex(grid)
    change = vertex_change(tiny(cls, grid), grid, v)
    neighbours = hops_from(grid, v) == 1
    assert neighbours.sum() == 14  # an interior BCC vertex: 8 diagonal + 6 axial edges
    assert (change[neighbours] > 0).all()


@pytest.mark.parametrize("v", [0, 500])
def test_gnn_sees_exactly_as_many_hops_as_it_has_blocks(v):
    grid = bcc_grid(16)
    model = tiny(GNN, grid)
    change = vertex_change(model, grid, v)
    within = hops_from(grid, v) <= model.config.num_blocks
    assert (change[within] > 0).all()
    assert (change[~within] == 0).all()


# four of the network's own cells away: a BCC U-Net cell is two lattice steps wide
@pytest.mark.parametrize(("cls", "r", "far"), [(UNet3D, 16, 4), (UNet3DBCC, 24, 8)])
def test_unet_change_is_strongest_near_the_vertex(cls, r, far):
    # GroupNorm statistics and attention spread a little of any change everywhere; the
    # convolutions must still carry most of it to the lattice neighbourhood
    grid = bcc_grid(r)
    v = central_vertex(grid)
    change = vertex_change(tiny(cls, grid), grid, v)
    steps = np.abs(grid.lattice_index - grid.lattice_index[v]).max(1)
    neighbours = hops_from(grid, v) == 1
    assert change[neighbours].mean() > 3 * change[steps >= far].mean()


def reference_attention(module: SelfAttention, h: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) v per head, written out: qkv's channels are (q, k, v) x
    heads x d, the order the bundled model's weights were trained in."""
    b, c = h.shape[:2]
    d = c // module.heads
    qkv = module.qkv(module.norm(h)).reshape(b, 3, module.heads, d, -1)
    q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]  # [B, heads, d, N]
    weights = torch.softmax(torch.einsum("bhdn,bhdm->bhnm", q, k) / d**0.5, dim=-1)
    y = torch.einsum("bhnm,bhdm->bhdn", weights, v).reshape(h.shape)
    return h + module.proj(y)


@pytest.mark.parametrize("channels_last", [False, True])
def test_attention_is_softmax_attention_and_hands_sdpa_contiguous_heads(channels_last, monkeypatch):
    cfg = UNet3DConfig.preset("tiny")
    module = SelfAttention(8, cfg).double()
    h = torch.randn(2, 8, 4, 4, 4, dtype=torch.float64)
    if channels_last:
        module.to(memory_format=torch.channels_last_3d)
        h = h.contiguous(memory_format=torch.channels_last_3d)
    strides = []
    sdpa = F.scaled_dot_product_attention

    def recording(q, k, v, *args, **kwargs):
        strides.append([x.stride(-1) for x in (q, k, v)])
        return sdpa(q, k, v, *args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", recording)
    with torch.no_grad():
        out = module(h)
        expected = reference_attention(module, h)
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)
    # CUDA's fused kernels refuse any other stride and fall back to unfused math
    assert strides == [[1, 1, 1]]


@pytest.mark.parametrize("cls", DENOISERS)
def test_output_depends_on_the_timestep_and_samples_stay_apart(cls):
    grid = bcc_grid(8)
    model = tiny(cls, grid)
    x = torch.randn(1, grid.num_verts, 4).expand(2, -1, -1)
    with torch.no_grad():
        apart = model(x, torch.tensor([3, 800]))
        same = model(x, torch.tensor([3, 3]))
        alone = model(x[:1], torch.tensor([3]))
    assert (apart[0] - apart[1]).abs().max() > 1e-2 * apart.abs().max()
    torch.testing.assert_close(same[0], same[1])
    torch.testing.assert_close(apart[:1], alone)


# factories and checkpoints -----------------------------------------------------------------


@pytest.mark.parametrize("cls", DENOISERS)
def test_factory_follows_the_contract(cls):
    grid = bcc_grid(16)
    factory = mdcore.get("denoiser", NAME_OF[cls])
    assert isinstance(factory, DenoiserFactory)
    assert factory.config_class is CONFIG_OF[cls]
    with torch.device("meta"):
        model = factory(grid, None)
    assert type(model) is cls
    assert isinstance(model, Denoiser)
    assert {b.device.type for b in model.buffers()} == {"meta"}  # built where asked
    assert model.config == CONFIG_OF[cls].preset("small")
    other = next(c for c in CONFIGS if c is not CONFIG_OF[cls])
    with pytest.raises(MdError, match=f"expected a {CONFIG_OF[cls].__name__}"):
        factory(grid, other())


@pytest.mark.parametrize("cls", UNETS)
def test_the_unet_computes_the_same_in_either_lattice_layout(cls):
    grid = bcc_grid(8)
    model = tiny(cls, grid).double()
    x = torch.randn(2, grid.num_verts, 4, dtype=torch.float64)
    t = torch.tensor([5, 900])
    outputs = {}
    for layout in (frozenset({"cpu"}), frozenset()):
        model.channels_last = layout
        lattice = model._layout(model._volume(x))
        assert lattice.is_contiguous(memory_format=torch.channels_last_3d) == bool(layout)
        assert lattice.is_contiguous() != bool(layout)
        with torch.no_grad():
            outputs[layout] = model(x, t)
    first, second = outputs.values()
    assert torch.allclose(first, second, rtol=1e-10, atol=1e-12)
    assert first.abs().max() > 0.1

    # weights made channels-last take the lattice channels-last on any device (sampling on
    # CUDA makes them so), with the same result
    model.to(memory_format=torch.channels_last_3d)
    lattice = model._layout(model._volume(x))
    assert lattice.is_contiguous(memory_format=torch.channels_last_3d)
    assert not lattice.is_contiguous()
    with torch.no_grad():
        assert torch.allclose(model(x, t), first, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("cls", DENOISERS)
def test_a_compiled_denoiser_on_a_new_device_is_compiled_once(cls):
    """A forward that read the grid's per-device tables would fill them on its first call and
    be recompiled on its second (seen on an H200: one recompile of the paper U-Net per
    sampling run); the networks read their own buffers."""
    grid = bcc_grid(8)
    model = tiny(cls, grid).to("meta")  # a device the grid has built no tables for
    torch._dynamo.reset()
    compiled = torch.compile(model, backend="eager")
    x = torch.randn(2, grid.num_verts, 4, device="meta")
    t = torch.tensor([3, 700], device="meta")
    compiled(x, t)
    with torch.compiler.set_stance("fail_on_recompile"):
        assert compiled(x, t).shape == (2, grid.num_verts, 4)


@pytest.mark.parametrize("cls", DENOISERS)
def test_checkpoints_hold_weights_only(cls):
    model = tiny(cls, bcc_grid(8))
    assert set(model.state_dict()) == {name for name, _ in model.named_parameters()}
    assert len(list(model.buffers())) > 0


@pytest.mark.parametrize(("module", "cls"), [(unet3d, UNet3D), (unet3d_bcc, UNet3DBCC), (gnn, GNN)])
def test_hook_registers_a_factory_that_builds_the_class(module, cls):
    calls = []
    module.md_register_denoisers(
        register=lambda n, factory, *, description="": calls.append((n, factory, description))
    )
    [(name, factory, description)] = calls
    assert name == NAME_OF[cls]
    assert factory.load() is cls
    assert factory.config_class is CONFIG_OF[cls]
    assert "tiny" in description


def test_paper_unet_has_the_papers_size():
    with torch.device("meta"):
        model = UNet3D(bcc_grid(64), UNet3DConfig.preset("paper"))
    count = sum(p.numel() for p in model.parameters())
    assert abs(count - 365e6) < 0.1 * 365e6, count


# configs -----------------------------------------------------------------------------------


@pytest.mark.parametrize("config_class", CONFIGS)
def test_every_preset_round_trips_through_json(config_class):
    assert {"small", "tiny"} <= set(config_class.PRESETS)
    for name in config_class.PRESETS:
        config = config_class.preset(name)
        back = config_class.from_dict(json.loads(json.dumps(config.to_dict())))
        assert back == config
        assert all(type(getattr(back, f)) is type(getattr(config, f)) for f in config.to_dict())


def test_tuples_come_back_from_json_lists():
    config = UNet3DConfig.from_dict({"channel_mult": [1, 2], "attn_resolutions": [4]})
    assert config.channel_mult == (1, 2) and config.attn_resolutions == (4,)
    assert UNet3DConfig.preset("tiny", channel_mult=[1, 2, 2]).channel_mult == (1, 2, 2)
    assert UNet3DConfig.preset("tiny").to_dict()["channel_mult"] == [1, 2]


def test_presets_override_fields_and_defaults_are_small():
    assert UNet3DConfig.preset("tiny", dropout=0.3).dropout == 0.3
    assert UNet3DConfig.preset("paper").width == 128
    assert GNNConfig() == GNNConfig.preset("small")
    with pytest.raises(dataclasses.FrozenInstanceError):
        GNNConfig().width = 3


@pytest.mark.parametrize("config_class", CONFIGS)
def test_unknown_keys_and_presets_are_errors_that_name_them(config_class):
    with pytest.raises(MdError, match="bogus.*known: .*width"):
        config_class.from_dict({"width": 8, "bogus": 1})
    with pytest.raises(MdError, match="widht"):
        config_class.preset("tiny", widht=8)
    with pytest.raises(MdError, match="'huge'.*known presets: .*small, tiny"):
        config_class.preset("huge")


def test_unet_config_checks_group_norm_groups():
    with pytest.raises(MdError, match="groups=3 must divide every level's channels"):
        UNet3DConfig.preset("tiny", groups=3)


def test_the_contract_module_needs_no_torch():
    code = "import sys, mdcore.diffusion.denoiser; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# ONNX --------------------------------------------------------------------------------------


# torch's own exporter warnings, about its internals and about x and t sharing one batch Dim
@pytest.mark.filterwarnings("ignore:.*LeafSpec:FutureWarning", "ignore:# The axis name:UserWarning")
@pytest.mark.parametrize("cls", DENOISERS)
def test_onnx_export_matches_torch_at_any_batch(cls, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    grid = bcc_grid(8)
    model = tiny(cls, grid)
    path = tmp_path / "model.onnx"
    batch = torch.export.Dim("batch")
    torch.onnx.export(
        model,
        (torch.randn(2, grid.num_verts, 4), torch.tensor([1, 2])),
        str(path),
        dynamo=True,
        input_names=["x", "t"],
        output_names=["eps"],
        dynamic_shapes={"x": {0: batch}, "t": {0: batch}},
        opset_version=18,
        verbose=False,
    )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for b in (1, 3):
        x = torch.randn(b, grid.num_verts, 4)
        t = torch.randint(0, 1000, (b,))
        with torch.no_grad():
            expected = model(x, t).numpy()
        (got,) = session.run(None, {"x": x.numpy(), "t": t.numpy()})
        assert got.shape == expected.shape
        assert np.abs(got - expected).max() <= 1e-4 * np.abs(expected).max()


# families ------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", DENOISERS)
def test_a_family_label_changes_the_prediction_and_none_is_the_null_label(cls):
    grid = bcc_grid(8)
    model = tiny(cls, grid, num_classes=3)
    x = torch.randn(2, grid.num_verts, 4, generator=torch.Generator().manual_seed(1))
    t = torch.tensor([10, 600])
    with torch.no_grad():
        eps = {label: model(x, t, torch.full((2,), label)) for label in range(4)}
        unlabelled = model(x, t)
    for a in range(4):
        for b in range(a):
            assert (eps[a] - eps[b]).abs().max() > 1e-4, (a, b)
    torch.testing.assert_close(unlabelled, eps[3], rtol=0, atol=0)  # row 3: "no family"
    mixed = model(x, t, torch.tensor([0, 2]))  # each row reads its own label
    torch.testing.assert_close(mixed[0], eps[0][0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(mixed[1], eps[2][1], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("cls", DENOISERS)
def test_a_network_without_families_has_no_label_weights_and_refuses_a_label(cls):
    grid = bcc_grid(8)
    model = tiny(cls, grid)
    assert not any("label" in name for name in model.state_dict())
    x = torch.zeros(1, grid.num_verts, 4)
    with pytest.raises(MdError, match="trained without families"):
        model(x, torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long))
    conditional = tiny(cls, grid, num_classes=2)
    with pytest.raises(MdError, match="one family per sample"):
        conditional(x, torch.zeros(1, dtype=torch.long), torch.zeros(2, dtype=torch.long))
