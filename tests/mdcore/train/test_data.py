"""The training dataset: which records it reads, strictly, and the order steps read them in."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
import torch

import mdcore
from mdcore.errors import MdError
from mdcore.records.manifest import Manifest
from mdcore.records.record import RecordError, load_record, save_record
from mdcore.train.data import BatchOrder, GridDataset
from tests.mdcore.train.helpers import write_dataset


def test_reads_the_latest_ok_records_as_sdf_and_offsets(tmp_path):
    write_dataset(tmp_path, count=3, failed=1)
    # the latest entry wins: shape1, fitted and then failed on a rerun, is not read
    Manifest(tmp_path).append(
        {"source": "meshes/shape1.obj", "record": "shape1.safetensors", "status": "failed"}
    )
    data = GridDataset.load(tmp_path)
    assert data.names == ("shape0.safetensors", "shape2.safetensors")
    assert data.grid_key == "bcc-8" and data.deform_scale == 1.0
    assert data.x.dtype == torch.float32 and data.x.shape == (2, 126, 4)
    record = load_record(tmp_path / "shape2.safetensors")
    assert torch.equal(data.x[1, :, 0], record.sdf)
    assert torch.equal(data.x[1, :, 1:], record.deform)


def test_a_folder_without_fitted_records_says_to_run_fit(tmp_path):
    with pytest.raises(
        MdError, match=r"missing: no such dataset folder; fit meshes into it first \(md fit\)"
    ):
        GridDataset.load(tmp_path / "missing")
    write_dataset(tmp_path, count=0, failed=2)
    with pytest.raises(MdError) as error:
        GridDataset.load(tmp_path)
    assert str(error.value) == (
        f"{tmp_path} has no fitted records (manifest.jsonl with status ok); run md fit first"
    )


def test_a_missing_record_file_is_an_error_not_skipped(tmp_path):
    write_dataset(tmp_path, count=2)
    (tmp_path / "shape1.safetensors").unlink()
    with pytest.raises(RecordError, match="shape1.safetensors: no such grid record"):
        GridDataset.load(tmp_path)


def test_records_of_two_grids_are_refused_naming_both(tmp_path):
    write_dataset(tmp_path / "a", count=2, resolution=8)
    write_dataset(tmp_path / "b", count=1, resolution=16)
    (tmp_path / "b" / "shape0.safetensors").rename(tmp_path / "a" / "big.safetensors")
    Manifest(tmp_path / "a").append(
        {"source": "z.obj", "record": "big.safetensors", "status": "ok"}
    )
    with pytest.raises(MdError, match=r"shape0.safetensors is bcc-8 but big.safetensors is bcc-16"):
        GridDataset.load(tmp_path / "a")


def test_records_of_two_deform_scales_are_refused_naming_both(tmp_path):
    write_dataset(tmp_path, count=3)
    record = load_record(tmp_path / "shape1.safetensors")
    save_record(tmp_path / "shape1.safetensors", dataclasses.replace(record, deform_scale=2.0))
    with pytest.raises(
        MdError,
        match=r"mix deform scales: shape0.safetensors has 1.0 but "
        r"shape1.safetensors has 2.0; refit them with one fit preset",
    ):
        GridDataset.load(tmp_path)


def test_the_run_grid_must_match_the_records(tmp_path):
    data = GridDataset.load(write_dataset(tmp_path, count=2))
    assert len(data) == 2
    bcc = mdcore.get("grid", "bcc")
    data.check_grid(bcc(resolution=8))
    message = f"records in {tmp_path} are bcc-8 but the checkpoint is bcc-16"
    with pytest.raises(MdError, match=re.escape(message)):
        data.check_grid(bcc(resolution=16), "the checkpoint")
    # the same grid name with another vertex count: records from another md version
    older = dataclasses.replace(data, x=data.x[:, :100])
    with pytest.raises(MdError, match=r"hold 100 vertices but the grid bcc-8 built here has 126"):
        older.check_grid(bcc(resolution=8))


def test_every_epoch_reads_every_sample_once_in_a_seeded_order():
    order = BatchOrder(size=6, batch=4, seed=3)
    stream = np.concatenate([order.global_indices(s) for s in range(6)])  # 4 epochs
    for epoch in stream.reshape(4, 6):
        assert sorted(epoch) == list(range(6))
    assert not np.array_equal(stream[:6], stream[6:12])  # a new permutation per epoch
    again = BatchOrder(size=6, batch=4, seed=3)
    assert np.array_equal(again.global_indices(5), order.global_indices(5))
    other = BatchOrder(size=6, batch=4, seed=4)
    assert not np.array_equal(
        np.concatenate([other.global_indices(s) for s in range(3)]), stream[:12]
    )
    assert order.position(3) == (2, 0) and order.position(4) == (2, 4)


def test_processes_share_out_the_global_batch():
    ranks = [BatchOrder(size=10, batch=6, seed=0, rank=r, world=3) for r in range(3)]
    single = BatchOrder(size=10, batch=6, seed=0)
    for step in range(4):
        parts = [order.indices(step) for order in ranks]
        interleaved = np.stack(parts, axis=1).reshape(-1)
        assert np.array_equal(interleaved, single.indices(step))


def test_several_folders_are_families_named_by_their_folders(tmp_path):
    write_dataset(tmp_path / "chair", count=3)
    write_dataset(tmp_path / "table", count=2, seed=1)
    data = GridDataset.load_families([tmp_path / "chair", tmp_path / "table"])
    assert data.families == ("chair", "table")
    assert data.labels.tolist() == [0, 0, 0, 1, 1]
    table = GridDataset.load(tmp_path / "table")
    assert torch.equal(data.x[3:], table.x)
    assert data.names[3:] == tuple(f"table/{name}" for name in table.names)
    assert data.source() == {
        "folder": str(tmp_path),
        "records": 5,
        "families": {"chair": 3, "table": 2},
    }
    one = GridDataset.load_families([tmp_path / "chair"])
    assert one.families == () and one.labels is None
    assert one.source() == {"folder": str(tmp_path / "chair"), "records": 3}


def test_families_of_one_name_or_of_two_grids_are_refused(tmp_path):
    write_dataset(tmp_path / "a" / "chair")
    write_dataset(tmp_path / "b" / "chair")
    write_dataset(tmp_path / "table", resolution=16)
    with pytest.raises(MdError, match="two dataset folders are named chair"):
        GridDataset.load_families([tmp_path / "a" / "chair", tmp_path / "b" / "chair"])
    with pytest.raises(MdError, match="bcc-16 .* bcc-8"):
        GridDataset.load_families([tmp_path / "a" / "chair", tmp_path / "table"])
