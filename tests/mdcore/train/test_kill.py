"""md train killed (SIGKILL) or stopped (SIGINT, SIGTERM) at every file operation of a
checkpoint write: each time, md train --resume continues to the weights of the run that was
never interrupted, bit for bit, and leaves no temp file or folder behind.

The operations are those one instrumented run counts (tests/mdcore/train/kill_points.py):
the checkpoint of step 4 of a tiny run checkpointed every 2 steps, keeping 1, so the write
also removes the checkpoint of step 2. Each point is one run, resumed from step 2.
"""

from __future__ import annotations

import functools
import os
import shutil
import signal
import tempfile
from pathlib import Path

import pytest

from mdcore.atomic import TEMP_PATTERN
from mdcore.train.logs import read_metrics
from mdcore.train.run_folder import CHECKPOINTS, checkpoint_folder
from tests.mdcore.train.helpers import assert_same_files
from tests.mdcore.train.kill_points import md
from tests.runs import synthetic_dataset

#: a new run: checkpoints at steps 2, 4 and 6, each one removing the one before
NEW = ["--denoiser", "unet3d", "--preset", "tiny", "--batch", "2", "--device", "cpu"]
NEW += ["--checkpoint-every", "2", "--keep", "1", "--log-every", "1"]
SIGNALS = (signal.SIGKILL, signal.SIGINT, signal.SIGTERM)


@functools.cache
def operations() -> tuple[str, ...]:
    """The file operations of the checkpoint write after step 2, counted by one run."""
    with tempfile.TemporaryDirectory() as folder:
        records = synthetic_dataset(Path(folder) / "records")
        run = Path(folder) / "run"
        code, output, counted = md("train", records, "--out", run, *NEW, "--steps", "4", after=2,
                                   log=Path(folder) / "log")  # fmt: skip
    assert code == 0 and counted, output
    return tuple(counted)


def pytest_generate_tests(metafunc):
    if "point" in metafunc.fixturenames:
        names = [*operations(), "end"]
        cases = [
            pytest.param(i, s, id=f"{i:02d}-{name.split('(')[0]}-{s.name}")
            for i, name in enumerate(names)
            for s in SIGNALS
        ]
        metafunc.parametrize("point, signum", cases)


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("records"))


@pytest.fixture(scope="module")
def whole(records, tmp_path_factory):
    """The run never interrupted, to step 6."""
    folder = tmp_path_factory.mktemp("whole")
    code, output, counted = md("train", records, "--out", folder / "run", *NEW, "--steps", "6",
                               after=2, log=folder / "log")  # fmt: skip
    assert code == 0, output
    assert tuple(counted) == operations()  # the points tested are this run's operations
    return folder / "run"


@pytest.fixture(scope="module")
def at_step_2(records, tmp_path_factory):
    """A run stopped after its checkpoint of step 2, for --resume --steps 6."""
    folder = tmp_path_factory.mktemp("at-step-2")
    code, output, _ = md("train", records, "--out", folder / "run", *NEW, "--steps", "2",
                         log=folder / "log")  # fmt: skip
    assert code == 0, output
    return folder / "run"


def leftovers(run: Path) -> list[str]:
    """Temp files and folders anywhere in ``run``."""
    return [
        str(Path(root, name).relative_to(run))
        for root, folders, files in os.walk(run)
        for name in folders + files
        if TEMP_PATTERN.fullmatch(name)
    ]


def test_a_kill_at_any_file_operation_of_a_checkpoint_write_resumes_exactly(
    records, whole, at_step_2, tmp_path, point, signum
):
    run = shutil.copytree(at_step_2, tmp_path / "run")
    code, output, _ = md("train", records, "--out", run, "--resume", "--steps", "6", after=2,
                         point=point, signum=signum, log=tmp_path / "killed")  # fmt: skip
    names = operations()
    renamed = next(
        i for i, name in enumerate(names) if name.endswith("-> checkpoints/step-00000004)")
    )
    if signum == signal.SIGKILL:
        assert code == -signal.SIGKILL, output
        start = 4 if point > renamed else 2  # the rename makes the checkpoint, or not
    else:  # deferred: the write ends whole, then the run stops as Ctrl-C stops it
        assert code == 130, output
        assert "md train: stopped after step 4, checkpoint written; --resume continues" in output
        start = 4

    code, output, _ = md("train", records, "--out", run, "--resume", log=tmp_path / "resumed")
    assert code == 0, output
    assert f"resuming from {checkpoint_folder(run, start)} (step {start})\n" in output
    assert leftovers(run) == []
    assert sorted(os.listdir(run / CHECKPOINTS)) == ["step-00000006"]
    assert_same_files(checkpoint_folder(whole, 6), checkpoint_folder(run, 6))
    assert read_metrics(run) and [(r.step, r.loss) for r in read_metrics(run)] == [
        (r.step, r.loss) for r in read_metrics(whole)
    ]
