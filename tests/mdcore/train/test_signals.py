"""Ctrl-C and SIGTERM in training: the step (and a checkpoint write) finishes, a checkpoint is
written, the handlers come back."""

from __future__ import annotations

import signal

import pytest

from mdcore.train import checkpoint
from mdcore.train.run_config import read_run_config
from mdcore.train.run_folder import survey
from mdcore.train.session import open_run, train
from mdcore.train.signals import StopRequest
from tests.mdcore.train.helpers import assert_same_files, newest


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_step_finishes_the_step_and_checkpoints_it(data, tmp_path, signum):
    options = {"steps": 6, "batch": 2, "checkpoint_every": 100, "log_every": 1}
    whole = tmp_path / "whole"
    train(data, whole, denoiser="gnn", preset="tiny", options=options)

    cut = tmp_path / "cut"
    session = open_run(data, cut, denoiser="gnn", preset="tiny", options=options)
    real_step = session.trainer.step

    def step_signalled_at_4(x0, step, labels=None):
        if step == 4:  # the fifth step: the signal lands before its update
            signal.raise_signal(signum)
        return real_step(x0, step, labels)

    session.trainer.step = step_signalled_at_4
    before = signal.getsignal(signum)  # a background job (nohup, CI) may ignore SIGINT
    with pytest.raises(KeyboardInterrupt, match="after step 5"):
        session.train()
    assert signal.getsignal(signum) == before
    resumed = open_run(data, cut, resume=True)
    assert resumed.config.step == 5
    resumed.train()
    assert_same_files(newest(whole), newest(cut))


def test_a_signal_in_a_deferred_block_is_noted_and_the_handler_comes_back():
    stop = StopRequest(enabled=True)
    before = signal.getsignal(signal.SIGTERM)
    with stop.deferred():
        assert signal.getsignal(signal.SIGTERM) != before
        signal.raise_signal(signal.SIGTERM)
    assert stop.requested and signal.getsignal(signal.SIGTERM) == before


def test_disabled_it_leaves_the_handlers_alone():
    stop = StopRequest(enabled=False)
    before = signal.getsignal(signal.SIGINT)
    with stop.deferred():
        assert signal.getsignal(signal.SIGINT) == before
    assert not stop.requested


def refuse(signum, frame):
    """The signal's own action, had it not been deferred (ending pytest, for SIGTERM)."""
    raise AssertionError(f"signal {signum} reached its handler during the checkpoint write")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_a_checkpoint_write_waits_until_the_checkpoint_is_whole(
    data, tmp_path, signum, monkeypatch
):
    options = {"steps": 6, "batch": 2, "checkpoint_every": 2, "log_every": 1}
    whole = tmp_path / "whole"
    train(data, whole, denoiser="gnn", preset="tiny", options=options)

    real = checkpoint.save_file

    def signalled(tensors, path, metadata):
        if metadata["step"] == "4" and "ema.safetensors" in path:  # the weights are written
            signal.raise_signal(signum)
        return real(tensors, path, metadata=metadata)

    monkeypatch.setattr(checkpoint, "save_file", signalled)
    cut = tmp_path / "cut"
    previous = signal.signal(signum, refuse)
    try:
        with pytest.raises(KeyboardInterrupt, match="stopped after step 4, checkpoint written"):
            train(data, cut, denoiser="gnn", preset="tiny", options=options)
        assert signal.getsignal(signum) is refuse
    finally:
        signal.signal(signum, previous)
    monkeypatch.undo()
    assert survey(cut, read_run_config(cut), digests=True).found.step == 4
    train(data, cut, resume=True)
    assert_same_files(newest(whole), newest(cut))
