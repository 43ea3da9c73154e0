"""The training loop: what the loss sees, that it learns, exact resume, DDP, and its errors."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

import mdcore
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.train.checkpoint import load_checkpoint
from mdcore.train.config import TrainConfig
from mdcore.train.data import GridDataset
from mdcore.train.distributed import DistInfo
from mdcore.train.logs import read_metrics
from mdcore.train.loop import (
    Trainer,
    open_run,
    shift_offsets,
    step_draws,
    train,
)
from tests.mdcore.train.helpers import write_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return GridDataset.load(write_dataset(tmp_path_factory.mktemp("data")))


def tiny_unet(resolution=8):
    grid = mdcore.get("grid", "bcc")(resolution=resolution)
    factory = mdcore.get("denoiser", "unet3d")
    torch.manual_seed(0)
    return grid, factory(grid, factory.config_class.preset("tiny"))


# what the loss sees ------------------------------------------------------------------------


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


# learning ----------------------------------------------------------------------------------


def test_a_tiny_run_overfits_a_handful_of_records(data, tmp_path):
    options = {"steps": 240, "batch": 4, "lr": 2e-3, "warmup": 10, "log_every": 1}
    options["checkpoint_every"] = 240
    train(data, tmp_path / "run", denoiser="unet3d", preset="tiny", options=options)
    losses = [row.loss for row in read_metrics(tmp_path / "run")]
    assert len(losses) == 240
    # t is drawn per step, so single losses are noisy: compare averages
    start, end = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert start > 0.8  # a fresh U-Net predicts eps = 0: loss ~ E[eps^2] = 1
    assert end < start / 3


def test_bf16_autocast_trains(data, tmp_path):
    options = {"steps": 2, "batch": 2, "precision": "bf16", "log_every": 1}
    result = train(data, tmp_path / "run", denoiser="gnn", preset="tiny", options=options)
    assert result.step == 2 and 0 < result.loss < 10


# exact resume ------------------------------------------------------------------------------


def tensors(path):
    return load_file(str(path))


def assert_same_files(a, b, names=("model", "ema", "train_state")):
    for name in names:
        first, second = tensors(a / f"{name}.safetensors"), tensors(b / f"{name}.safetensors")
        assert first.keys() == second.keys()
        for key in first:
            assert torch.equal(first[key], second[key]), f"{name}: {key}"


class Interrupt(Exception):
    pass


class ChannelsLastTrainer(Trainer):
    """The trainer with the weights channels-last, as compiled training on CUDA has them."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs, channels_last=True)


@pytest.mark.parametrize(
    "denoiser, preset, channels_last",
    [("unet3d", "tiny", False), ("gnn", "small", False), ("unet3d", "tiny", True)],
    ids=["unet3d", "gnn-dropout", "unet3d-channels-last"],
)
def test_resuming_an_interrupted_run_gives_the_uninterrupted_weights_bit_for_bit(
    data, tmp_path, denoiser, preset, channels_last, monkeypatch
):
    # batch 3 of 4 records crosses epochs mid-batch; the warm-up spans the interruption; the
    # gnn's small preset has dropout, whose masks must be redrawn alike too; channels-last
    # weights get their optimiser state back in their own layout
    if channels_last:
        monkeypatch.setattr("mdcore.train.loop.Trainer", ChannelsLastTrainer)
    options = {"steps": 7, "batch": 3, "warmup": 5, "checkpoint_every": 3, "log_every": 1}
    whole = tmp_path / "whole"
    train(data, whole, denoiser=denoiser, preset=preset, options=options)

    cut = tmp_path / "cut"

    def stop_at_5(step):
        if step == 5:  # past the checkpoint of step 3: steps 4 and 5 are lost
            raise Interrupt

    session = open_run(data, cut, denoiser=denoiser, preset=preset, options=options)
    with pytest.raises(Interrupt):
        session.train(on_step=stop_at_5)
    resumed = open_run(data, cut, resume=True)
    assert resumed.config.step == 3
    model, optimizer = resumed.trainer.model, resumed.trainer.optimizer
    for param in model.parameters():
        assert all(v.stride() == param.stride() for v in optimizer.state[param].values() if v.dim())
    if channels_last:
        assert model.conv_in.weight.is_contiguous(memory_format=torch.channels_last_3d)
    resumed.train()

    assert_same_files(whole, cut)
    assert [r.loss for r in read_metrics(cut)] == [r.loss for r in read_metrics(whole)]
    assert [r.step for r in read_metrics(cut)] == list(range(1, 8))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_step_finishes_the_step_and_checkpoints_it(data, tmp_path, signum):
    options = {"steps": 6, "batch": 2, "checkpoint_every": 100, "log_every": 1}
    whole = tmp_path / "whole"
    train(data, whole, denoiser="gnn", preset="tiny", options=options)

    cut = tmp_path / "cut"
    session = open_run(data, cut, denoiser="gnn", preset="tiny", options=options)
    real_step = session.trainer.step

    def step_signalled_at_4(x0, step):
        if step == 4:  # the fifth step: the signal lands before its update
            signal.raise_signal(signum)
        return real_step(x0, step)

    session.trainer.step = step_signalled_at_4
    before = signal.getsignal(signum)  # a background job (nohup, CI) may ignore SIGINT
    with pytest.raises(KeyboardInterrupt, match="after step 5"):
        session.train()
    assert signal.getsignal(signum) == before
    resumed = open_run(data, cut, resume=True)
    assert resumed.config.step == 5
    resumed.train()
    assert_same_files(whole, cut)


def test_resume_continues_to_a_larger_step_count(data, tmp_path):
    options = {"steps": 2, "batch": 2, "log_every": 1}
    train(data, tmp_path / "run", denoiser="gnn", preset="tiny", options=options)
    result = train(data, tmp_path / "run", resume=True, options={"steps": 4})
    assert result.step == 4 and load_checkpoint(tmp_path / "run").config.train["steps"] == 4


# errors ------------------------------------------------------------------------------------


def test_a_nan_loss_stops_and_leaves_the_last_good_checkpoint(data, tmp_path):
    run = tmp_path / "run"
    options = {"steps": 6, "batch": 2, "checkpoint_every": 2, "log_every": 10}
    session = open_run(data, run, denoiser="gnn", preset="tiny", options=options)
    calls = []

    def poison(_module, _inputs, out):
        calls.append(1)
        return out * float("nan") if len(calls) >= 3 else out

    session.trainer.model.register_forward_hook(poison)
    digests = {}

    def remember(step):
        if step == 3:  # after the checkpoint of step 2, which follows on_step(2)
            digests.update({p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files()})

    def files():
        return sorted(p for p in run.iterdir() if p.suffix in (".safetensors", ".json"))

    with pytest.raises(MdError) as error:
        session.train(on_step=remember)
    assert str(error.value) == (
        f"loss became nan at step 3; the last good checkpoint (step 2) is intact in {run} "
        f"(lower --lr, or resume from it)"
    )
    assert digests == {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files()}
    checkpoint = load_checkpoint(run)
    assert checkpoint.config.step == 2
    assert all(torch.isfinite(p).all() for p in checkpoint.model.parameters())


def test_records_of_another_grid_than_the_run_are_refused_naming_both(data, tmp_path):
    train(data, tmp_path / "run", denoiser="gnn", preset="tiny", options={"steps": 1, "batch": 2})
    other = GridDataset.load(write_dataset(tmp_path / "d16", count=2, resolution=16))
    with pytest.raises(MdError, match=r"records in .*d16 are bcc-16 but the run is bcc-8"):
        open_run(other, tmp_path / "run", resume=True)


def test_resume_with_another_denoiser_or_preset_names_both(data, tmp_path):
    run = tmp_path / "run"
    train(data, run, denoiser="gnn", preset="tiny", options={"steps": 1, "batch": 2})
    with pytest.raises(MdError, match=r"holds gnn \(preset tiny\) on bcc-8 but unet3d \(preset"):
        open_run(data, run, resume=True, denoiser="unet3d")
    with pytest.raises(MdError, match=r"holds gnn \(preset tiny\) .* but gnn \(preset small\)"):
        open_run(data, run, resume=True, preset="small")
    with pytest.raises(MdError, match=r"already holds gnn \(preset tiny\) on bcc-8 at step 1"):
        open_run(data, run, denoiser="gnn", preset="tiny")


def test_a_batch_that_does_not_split_over_the_processes_is_refused():
    with pytest.raises(MdError, match="--batch 5 does not split over 2 processes"):
        DistInfo(rank=0, world=2).local_batch(5)


def test_tensorboard_without_the_package_says_how_to_install_it(data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    with pytest.raises(MdError, match=r"pip install meshdiffusion\[tensorboard\]"):
        open_run(data, tmp_path / "run", denoiser="gnn", preset="tiny", tensorboard=True)
    assert not (tmp_path / "run").exists()  # refused before anything is written


def test_tensorboard_gets_each_logged_row(data, tmp_path, monkeypatch):
    scalars, opened = [], []

    class Writer:  # stands in for torch's SummaryWriter (tensorboard is an optional extra)
        def __init__(self, folder):
            opened.append(folder)

        def add_scalar(self, tag, value, step):
            scalars.append((tag, step))

        def flush(self):
            pass

        def close(self):
            pass

    fake = type(sys)("torch.utils.tensorboard")
    fake.SummaryWriter = Writer
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    options = {"steps": 2, "batch": 2, "log_every": 1, "checkpoint_every": 2, "warmup": 1}
    train(data, tmp_path / "run", denoiser="gnn", preset="tiny", options=options, tensorboard=True)
    assert opened == [str(tmp_path / "run" / "tensorboard")]
    tags = ("train/loss", "train/lr", "train/samples_per_s")
    assert scalars == [(tag, step) for step in (1, 2) for tag in tags]


# data parallel -----------------------------------------------------------------------------


@pytest.mark.skipif(
    not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
    reason="this torch has no torch.distributed with gloo (torchrun)",
)
def test_two_gloo_processes_train_as_one_on_the_same_global_batch(data, tmp_path):
    args = ["--denoiser", "unet3d", "--preset", "tiny", "--steps", "3", "--batch", "4"]
    args += ["--log-every", "1", "--checkpoint-every", "3", "--device", "cpu", "--warmup", "1"]
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    result = subprocess.run(
        [*launch, "-m", "md_cli", "train", str(data.folder), "--out", str(tmp_path / "two")] + args,
        capture_output=True,
        text=True,
        env={**env, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("over 2 process(es)") == 1  # only rank 0 prints
    options = {"steps": 3, "batch": 4, "log_every": 1, "checkpoint_every": 3, "warmup": 1}
    train(data, tmp_path / "one", denoiser="unet3d", preset="tiny", options=options)

    two, one = read_metrics(tmp_path / "two"), read_metrics(tmp_path / "one")
    assert [r.step for r in two] == [1, 2, 3]
    for a, b in zip(two, one, strict=True):
        assert a.loss == pytest.approx(b.loss, rel=1e-5)
    assert load_checkpoint(tmp_path / "two").config.step == 3
    weights_two = tensors(tmp_path / "two" / "model.safetensors")
    for key, value in tensors(tmp_path / "one" / "model.safetensors").items():
        assert F.l1_loss(weights_two[key], value) <= 1e-5 * (value.abs().mean() + 1e-8), key
