"""The run folder: a checkpoint folder appears whole or not at all, the newest K stay, and
what killed writers left is removed when a run starts or resumes."""

from __future__ import annotations

import json
import os

import pytest

from mdcore.atomic import WriteError
from mdcore.errors import MdError
from mdcore.folder_lock import LOCK_NAME, hold
from mdcore.train.commit import commit_folder
from mdcore.train.manifest import CheckpointManifest
from mdcore.train.run_config import read_run_config
from mdcore.train.run_folder import checkpoint_folder, survey
from mdcore.train.session import open_run, train

TINY = {"steps": 4, "batch": 2, "checkpoint_every": 1, "log_every": 1, "warmup": 1}


def names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_folder_is_committed_whole_with_its_manifest_last(tmp_path):
    final = tmp_path / "checkpoints" / "step-00000003"
    seen = []

    def tensors(path):
        seen.append(names(path.parent))  # the temp folder, as the write goes on
        assert not final.exists()
        path.write_bytes(b"weights")

    commit_folder(final, "0123456789abcdef", 3, [("config.json", b"{}"), ("w.bin", tensors)])
    assert seen == [["config.json"]]
    assert names(final) == ["config.json", "manifest.json", "w.bin"]
    assert names(final.parent) == ["step-00000003"]
    manifest = CheckpointManifest.load(final / "manifest.json")
    assert (manifest.run_id, manifest.step, list(manifest.files)) == (
        "0123456789abcdef",
        3,
        ["config.json", "w.bin"],
    )
    assert manifest.files["w.bin"]["size"] == 7


def test_a_write_that_fails_leaves_nothing_and_names_the_file(tmp_path):
    final = tmp_path / "checkpoints" / "step-00000003"

    def full(path):
        path.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(WriteError) as error:
        commit_folder(final, "id", 3, [("config.json", b"{}"), ("w.bin", full)])
    assert (
        str(error.value)
        == f"cannot write {final / 'w.bin'}: the disk is full; free some space and rerun"
    )
    assert names(final.parent) == []
    with pytest.raises(KeyboardInterrupt):  # not only errors: an interrupt takes its temps too
        commit_folder(
            final, "id", 3, [("w.bin", lambda path: (_ for _ in ()).throw(KeyboardInterrupt))]
        )
    assert names(final.parent) == []


def test_the_newest_keep_checkpoints_stay(data, tmp_path):
    run = tmp_path / "run"
    train(data, run, denoiser="gnn", preset="tiny", options={**TINY, "keep": 2})
    assert names(run / "checkpoints") == ["step-00000003", "step-00000004"]
    train(data, run, resume=True, options={"steps": 5, "keep": 3})
    assert names(run / "checkpoints") == ["step-00000003", "step-00000004", "step-00000005"]


def test_a_fresh_start_into_a_run_that_never_checkpointed_removes_its_leftovers(data, tmp_path):
    run = tmp_path / "run"
    stopped = {**TINY, "checkpoint_every": 100}

    class Killed(Exception):
        pass

    def killed_at_2(step):
        if step == 2:
            raise Killed

    session = open_run(data, run, denoiser="gnn", preset="tiny", options=stopped)
    with pytest.raises(Killed):
        session.train(on_step=killed_at_2)
    first_id = read_run_config(run).run_id
    # what a kill -9 during its first checkpoint and during a loss.png would have left
    half = run / "checkpoints" / ".step-00000002.0123456789abcdef.tmp"
    half.mkdir(parents=True)
    (half / "model.safetensors").write_bytes(b"half")
    unnamed = checkpoint_folder(run, 1)  # a final name without a manifest: not whole
    unnamed.mkdir()
    (run / ".loss.png.0123456789abcdef.tmp").write_bytes(b"half")
    with hold(run, "md train"):
        train(data, run, denoiser="gnn", preset="tiny", options=TINY)
    assert names(run) == [LOCK_NAME, "checkpoints", "config.json", "loss.png", "metrics.csv"]
    assert names(run / "checkpoints") == ["step-00000003", "step-00000004"]
    assert read_run_config(run).run_id != first_id  # a new run


def test_a_folder_holding_the_lock_alone_is_a_new_run(data, tmp_path):
    run = tmp_path / "run"
    with hold(run, "md train"):
        result = train(data, run, denoiser="gnn", preset="tiny", options={**TINY, "steps": 1})
    assert result.step == 1


@pytest.mark.parametrize(
    "edit, why",
    [
        (lambda m: m.update(step=9), "its manifest.json says step 9"),
        (lambda m: m["files"].pop("ema.safetensors"), "its manifest.json lists config.json, "),
        (lambda m: m.update(extra=1), "manifest.json: unknown checkpoint manifest key(s) extra"),
        (lambda m: m.pop("run_id"), "manifest.json: missing run_id; the checkpoint manifest "),
    ],
    ids=["step", "files", "extra-key", "missing-key"],
)
def test_a_manifest_that_does_not_fit_makes_its_checkpoint_not_whole(data, tmp_path, edit, why):
    run = tmp_path / "run"
    train(data, run, denoiser="gnn", preset="tiny", options=TINY)
    path = checkpoint_folder(run, 4) / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    found = survey(run, read_run_config(run), digests=True)
    assert found.found.step == 3
    ((damaged,),) = [found.damaged]
    assert damaged.folder == checkpoint_folder(run, 4) and why in damaged.why


def test_a_checkpoint_folder_of_another_run_is_refused(data, tmp_path):
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    train(data, ours, denoiser="gnn", preset="tiny", options=TINY)
    train(data, theirs, denoiser="gnn", preset="tiny", options={**TINY, "steps": 5})
    os.rename(checkpoint_folder(theirs, 5), checkpoint_folder(ours, 5))
    ids = read_run_config(ours).run_id, read_run_config(theirs).run_id
    with pytest.raises(MdError) as error:
        open_run(data, ours, resume=True)
    path = checkpoint_folder(ours, 5) / "manifest.json"
    assert str(error.value).startswith(
        f"{path} belongs to run {ids[1]} but the run is run {ids[0]}: it was copied in"
    )
