"""The optimisation step: what the loss sees, the draws of a step, the learning rate."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import mdcore
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.train.config import TrainConfig
from mdcore.train.distributed import DistInfo
from mdcore.train.step import Trainer, dropped_labels, shift_offsets, step_draws
from tests.mdcore.train.helpers import tiny_unet


def test_the_loss_ignores_lattice_cells_that_are_not_grid_sites(data):
    # The U-Net computes a value for every lattice cell, grid site or not. Writing noise into
    # its output volume at the non-site cells (a forward hook on the last layer) must leave
    # the training loss bit-identical, while the same noise at the sites must change it: so
    # only grid vertices, read back from their sites, reach the loss.
    grid, model = tiny_unet()
    torch.nn.init.normal_(model.out[-1].weight, std=0.1)  # a fresh net predicts eps = 0
    trainer = Trainer(model, NoiseSchedule(), TrainConfig(batch=4), torch.device("cpu"))
    sites = model.mask  # [1, 1, R, R, R], 1 at grid sites
    noise = torch.randn(4, 4, *sites.shape[2:], generator=torch.Generator().manual_seed(1))

    def loss_with(where):
        handle = model.out.register_forward_hook(lambda _m, _i, out: out + 5 * noise * where)
        try:
            with torch.no_grad():
                return trainer.loss(data.x, step=7)
        finally:
            handle.remove()

    with torch.no_grad():
        clean = trainer.loss(data.x, step=7)
    assert torch.equal(loss_with(1 - sites), clean)
    assert not torch.isclose(loss_with(sites), clean)


def test_the_loss_is_the_mean_squared_error_over_vertices_and_channels(data):
    grid, model = tiny_unet()
    torch.nn.init.normal_(model.out[-1].weight, std=0.1)
    schedule = NoiseSchedule()
    trainer = Trainer(model, schedule, TrainConfig(batch=4, shift=0.0), torch.device("cpu"))
    t, noise, _ = trainer.draws(3, grid.num_verts)
    a = torch.tensor(schedule.alphas_cumprod, dtype=torch.float64)[t][:, None, None]
    x_t = (a.sqrt() * data.x.double() + (1 - a).sqrt() * noise.double()).float()
    with torch.no_grad():
        predicted = model(x_t, t)
        expected = sum(
            (predicted[b, v, c].item() - noise[b, v, c].item()) ** 2
            for b in range(4)
            for v in range(grid.num_verts)
            for c in range(4)
        ) / (4 * grid.num_verts * 4)
        assert trainer.loss(data.x, 3).item() == pytest.approx(expected, rel=1e-5)


def test_the_shift_moves_every_offset_of_a_sample_alike_and_not_the_sdf(data):
    shift = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.0, -0.05]])
    moved = shift_offsets(data.x[:2], shift)
    assert torch.equal(moved[..., 0], data.x[:2, :, 0])
    assert torch.allclose(moved[..., 1:] - data.x[:2, :, 1:], shift[:, None, :].expand(2, 126, 3))


def test_the_draws_are_the_global_batch_cut_by_rank():
    config = TrainConfig(batch=4, seed=5)
    generator = torch.Generator()
    whole = step_draws(config, 1000, 2, 126, generator, DistInfo())
    for rank in (0, 1):
        part = step_draws(config, 1000, 2, 126, generator, DistInfo(rank=rank, world=2))
        for mine, everyone in zip(part, whole, strict=True):
            assert torch.equal(mine, everyone[rank::2])
    t, noise, shift = whole
    assert t.shape == (4,) and noise.shape == (4, 126, 4) and shift.abs().max() <= 0.005
    assert not torch.equal(step_draws(config, 1000, 3, 126, generator, DistInfo())[1], noise)


def test_the_learning_rate_warms_up_linearly():
    trainer = Trainer(
        tiny_unet()[1], NoiseSchedule(), TrainConfig(lr=1e-3, warmup=4), torch.device("cpu")
    )
    assert [trainer.lr_at(s) for s in range(6)] == pytest.approx(
        [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3]
    )


def test_dropped_labels_are_the_global_batch_cut_by_rank_and_a_share_near_the_rate():
    config = TrainConfig(batch=64, seed=5, label_dropout=0.25)
    generator = torch.Generator()
    labels = torch.arange(64) % 3
    whole = dropped_labels(config, 3, labels, 7, generator, DistInfo())
    for rank in (0, 1):
        part = dropped_labels(config, 3, labels[rank::2], 7, generator, DistInfo(rank, 2))
        assert torch.equal(part, whole[rank::2])
    kept = whole != 3
    assert torch.equal(whole[kept], labels[kept])  # the rest keep their family
    shares = [
        (dropped_labels(config, 3, labels, s, generator, DistInfo()) == 3).float().mean()
        for s in range(50)
    ]
    assert abs(float(torch.stack(shares).mean()) - 0.25) < 0.03
    assert torch.equal(dropped_labels(config, 3, labels, 7, generator, DistInfo()), whole)
    none = dropped_labels(dataclasses.replace(config, label_dropout=0.0), 3, labels, 7,
                          generator, DistInfo())  # fmt: skip
    assert torch.equal(none, labels)


def test_a_step_trains_the_rows_of_the_families_it_reads_and_no_other():
    grid = mdcore.get("grid", "bcc")(resolution=8)
    factory = mdcore.get("denoiser", "gnn")
    torch.manual_seed(0)
    model = factory(grid, factory.config_class.preset("tiny", num_classes=3))
    table = model.embed_label.table.weight
    before = table.detach().clone()
    config = TrainConfig(batch=4, warmup=0, label_dropout=0.0)
    trainer = Trainer(model, NoiseSchedule(), config, torch.device("cpu"))
    x0 = torch.randn(4, grid.num_verts, 4)
    for step in range(3):  # the first trains the zeroed output layer alone
        trainer.step(x0, step, torch.tensor([0, 0, 2, 0]))
    moved = (table.detach() - before).abs().amax(dim=1)
    assert moved[0] > 0 and moved[2] > 0
    assert moved[1] == 0 and moved[3] == 0  # family 1 and "no family" were not read


def test_the_draws_cover_their_ranges_and_follow_the_seed():
    """t uniform over all of [0, T), the shift over all of [-shift, shift]^3, and another seed
    draws other numbers (the step and the seed both seed the stream)."""
    config = TrainConfig(batch=64, seed=5, shift=0.2)
    generator = torch.Generator()
    draws = [step_draws(config, 4, s, 8, generator, DistInfo()) for s in range(4)]
    t, _, shift = (torch.cat(parts) for parts in zip(*draws, strict=True))
    assert set(t.tolist()) == {0, 1, 2, 3}
    assert shift.abs().max() <= 0.2 and shift.min() < -0.19 and shift.max() > 0.19
    other = dataclasses.replace(config, seed=6)
    for a, b in zip(
        step_draws(config, 1000, 2, 126, generator, DistInfo()),
        step_draws(other, 1000, 2, 126, generator, DistInfo()),
        strict=True,
    ):
        assert not torch.equal(a, b)
    labels = torch.zeros(64, dtype=torch.long)
    drops = [
        dropped_labels(
            dataclasses.replace(config, seed=s, label_dropout=0.5),
            1,
            labels,
            2,
            generator,
            DistInfo(),
        )  # fmt: skip
        for s in (5, 6)
    ]
    assert not torch.equal(*drops)


def test_dropout_masks_follow_the_step_and_the_process(data, monkeypatch):
    """What dropout draws inside the loss is seeded by (seed, step, rank): the processes of a
    data-parallel run drop different units, a resumed step drops the same ones, and runs of
    two seeds differ."""
    monkeypatch.setattr("mdcore.train.step.distributed.wrap", lambda model, info, device: model)
    grid, model = tiny_unet()

    def draws(rank: int, step: int, seed: int = 0) -> torch.Tensor:
        config = TrainConfig(batch=4, seed=seed)
        trainer = Trainer(model, NoiseSchedule(), config, torch.device("cpu"), DistInfo(rank, 2))
        seen = []

        def runner(x_t, t):  # what a Dropout layer would draw, recorded
            seen.append(torch.rand(16))
            return torch.zeros_like(x_t)

        trainer.runner = runner
        trainer.loss(data.x[:2], step)
        return seen[0]

    assert torch.equal(draws(0, 5), draws(0, 5))
    assert not torch.equal(draws(0, 5), draws(1, 5))
    assert not torch.equal(draws(0, 5), draws(0, 6))
    assert not torch.equal(draws(0, 5), draws(0, 5, seed=1))
