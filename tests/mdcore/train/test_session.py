"""A training run: that it learns, exact resume, a NaN stop, its logs and callbacks."""

from __future__ import annotations

import hashlib
import sys

import pytest
import torch

from mdcore.errors import MdError
from mdcore.train.checkpoint import load_checkpoint
from mdcore.train.logs import read_metrics
from mdcore.train.session import open_run, train
from mdcore.train.step import Trainer
from tests.mdcore.train.helpers import assert_same_files, newest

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
        monkeypatch.setattr("mdcore.train.session.Trainer", ChannelsLastTrainer)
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

    assert_same_files(newest(whole), newest(cut))
    assert [r.loss for r in read_metrics(cut)] == [r.loss for r in read_metrics(whole)]
    assert [r.step for r in read_metrics(cut)] == list(range(1, 8))


def test_resume_continues_to_a_larger_step_count(data, tmp_path):
    options = {"steps": 2, "batch": 2, "log_every": 1}
    train(data, tmp_path / "run", denoiser="gnn", preset="tiny", options=options)
    result = train(data, tmp_path / "run", resume=True, options={"steps": 4})
    assert result.step == 4 and load_checkpoint(tmp_path / "run").config.train["steps"] == 4


# errors and logs ---------------------------------------------------------------------------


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
            digests.update(files())

    def files():
        paths = sorted(p for p in run.rglob("*") if p.suffix in (".safetensors", ".json"))
        return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}

    with pytest.raises(MdError) as error:
        session.train(on_step=remember)
    assert str(error.value) == (
        f"loss became nan at step 3; the last good checkpoint (step 2) is intact in {run} "
        f"(lower lr, or resume from it)"
    )
    assert len(digests) == 7 and digests == files()
    checkpoint = load_checkpoint(run)
    assert checkpoint.config.step == 2
    assert all(torch.isfinite(p).all() for p in checkpoint.model.parameters())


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


# callbacks ---------------------------------------------------------------------------------


def test_on_start_sees_the_session_before_the_first_step(data, tmp_path):
    seen = []

    def start(session):
        seen.append(("start", session.config.step, session.done, session.train_config.steps))

    options = {"steps": 3, "batch": 2, "log_every": 2, "checkpoint_every": 3}
    kwargs = {"denoiser": "gnn", "preset": "tiny", "options": options}
    result = train(
        data,
        tmp_path / "run",
        on_start=start,
        on_step=lambda done: seen.append(("step", done)),
        on_log=lambda row: seen.append(("log", row.step)),
        **kwargs,
    )
    assert seen == [
        ("start", 0, False, 3),
        *[("step", 1), ("step", 2), ("log", 2), ("step", 3), ("log", 3)],
    ]
    assert result.step == 3
    seen.clear()
    again = train(data, tmp_path / "run", resume=True, on_start=start)
    assert seen == [("start", 3, True, 3)]  # at its step count: no step, no row
    assert again.step == 3 and again.loss != again.loss  # nan: nothing logged
