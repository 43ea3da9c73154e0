"""Data-parallel training: the batch split over processes, and two gloo processes under
torchrun training as one."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from mdcore.errors import FieldError
from mdcore.train.checkpoint import load_checkpoint
from mdcore.train.distributed import DistInfo
from mdcore.train.logs import read_metrics
from mdcore.train.run_folder import checkpoint_folder
from mdcore.train.session import train
from tests.mdcore.train.helpers import tensors


def test_a_batch_that_does_not_split_over_the_processes_is_refused():
    with pytest.raises(FieldError, match=r"^batch=5: does not split over 2 processes; use a "):
        DistInfo(rank=0, world=2).local_batch(5)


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
    weights_two = tensors(checkpoint_folder(tmp_path / "two", 3) / "model.safetensors")
    for key, value in tensors(checkpoint_folder(tmp_path / "one", 3) / "model.safetensors").items():
        assert F.l1_loss(weights_two[key], value) <= 1e-5 * (value.abs().mean() + 1e-8), key
