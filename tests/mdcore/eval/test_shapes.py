"""Shape sets: folders found, meshes and clouds loaded as normalised clouds, refusals named."""

import numpy as np
import pytest
import torch
import trimesh

from mdcore.errors import FieldError, MdError
from mdcore.eval.shapes import draw_seeds, find_shapes, load_draws, load_shapes, normalise
from mdcore.geometry.mesh_io import save_mesh


def test_normalise_centres_the_box_and_makes_its_longest_side_one():
    g = torch.Generator().manual_seed(0)
    points = torch.rand(3, 100, 3, generator=g) * torch.tensor([4.0, 1.0, 0.5]) + 7.0
    out = normalise(points)
    lo, hi = out.amin(1), out.amax(1)
    assert torch.allclose((lo + hi) / 2, torch.zeros(3, 3), atol=1e-6)
    assert torch.allclose((hi - lo).amax(1), torch.ones(3))
    ratios = (hi - lo) / (points.amax(1) - points.amin(1))
    assert torch.allclose(ratios, ratios[:, :1].expand(-1, 3))  # one scale on every axis
    single = normalise(points[0])
    assert torch.allclose(single, out[0])
    assert torch.allclose(normalise(points * 1e-3), out, atol=1e-5)  # small shapes grow
    with pytest.raises(MdError, match="coincide"):
        normalise(torch.ones(5, 3))


@pytest.fixture
def shape_folder(tmp_path):
    folder = tmp_path / "shapes"
    box = trimesh.creation.box((4.0, 1.0, 2.0)).apply_translation([3.0, -2.0, 1.0])
    save_mesh(box, folder / "a_box.obj")
    save_mesh(trimesh.creation.icosphere(2, radius=3.0), folder / "nested" / "b_ball.ply")
    np.save(folder / "c_cloud.npy", np.random.default_rng(0).normal(size=(300, 3)) * 5 + 2)
    (folder / "notes.txt").write_text("not a shape")
    return folder


def test_load_shapes_normalises_samples_and_subsamples(shape_folder):
    paths = find_shapes(shape_folder)
    assert [p.name for p in paths] == ["a_box.obj", "c_cloud.npy", "b_ball.ply"]
    shapes = load_shapes(paths, 128, seed=3)
    assert shapes.shape == (3, 128, 3) and shapes.dtype == torch.float32
    assert shapes.abs().max() <= 0.5 + 1e-6
    box = shapes[0]
    assert (box.amax(0) - box.amin(0)).tolist() == pytest.approx([1.0, 0.25, 0.5], abs=0.05)
    cloud = normalise(torch.as_tensor(np.load(paths[1]))).float()
    rows = {tuple(p) for p in cloud.tolist()}
    assert all(tuple(p) in rows for p in shapes[1].tolist())  # a subset of the cloud's points
    assert len({tuple(p) for p in shapes[1].tolist()}) == 128  # drawn without replacement
    assert torch.equal(load_shapes(paths, 128, seed=3), shapes)
    assert not torch.equal(load_shapes(paths, 128, seed=4), shapes)
    whole = load_shapes(paths[1:2], 300)[0]
    # exactly P points: all of the cloud's points, shuffled (a prefix is a random subset)
    assert not torch.equal(whole, cloud)
    assert torch.equal(whole[whole[:, 0].argsort()], cloud[cloud[:, 0].argsort()])


def test_load_draws_reads_each_file_once_and_draws_as_load_shapes(shape_folder, monkeypatch):
    import mdcore.eval.shapes as shapes

    paths = find_shapes(shape_folder)
    seeds = draw_seeds(3, 2)
    assert seeds[0] == 3 and len(set(draw_seeds(3, 5) + draw_seeds(4, 5))) == 10
    reads, meshes = [], []
    real_read = shapes.read_shape
    monkeypatch.setattr(shapes, "read_shape", lambda *a: reads.append(a[0]) or real_read(*a))
    draws = load_draws(paths, 64, seeds, on_mesh=lambda path, mesh: meshes.append((path, mesh)))
    assert draws.shape == (2, 3, 64, 3) and reads == paths
    for k, seed in enumerate(seeds):
        assert torch.equal(draws[k], load_shapes(paths, 64, seed=seed))
    assert not torch.equal(draws[0], draws[1])
    # the meshes, not the cloud, in their file's coordinates (the box spans 4 x 1 x 2 at x = 3)
    assert [path.name for path, _ in meshes] == ["a_box.obj", "b_ball.ply"]
    box = meshes[0][1].verts
    assert (box.amax(0) - box.amin(0)).tolist() == pytest.approx([4.0, 1.0, 2.0])
    assert box.mean(0)[0] == pytest.approx(3.0)


#: .npy clouds load_shapes refuses (asked for 64 points): name -> (array, reason)
NPY_REFUSALS = {
    "flat": (np.zeros((100, 2)), r"expected a point cloud of shape \[N, 3\]"),
    "nan": (np.full((100, 3), np.nan), "the cloud has NaN or infinite coordinates"),
    "pickled": (np.array([{"points": 1}] * 100, dtype=object), r"unreadable \.npy file \(.*pickle"),
    "one_point": (np.ones((100, 3)), "all points coincide"),
}


@pytest.mark.parametrize("name", NPY_REFUSALS)
def test_a_refused_cloud_is_named_with_the_reason(tmp_path, name):
    array, reason = NPY_REFUSALS[name]
    path = tmp_path / f"{name}.npy"
    np.save(path, array, allow_pickle=True)
    with pytest.raises(MdError, match=rf"{name}\.npy: {reason}"):
        load_shapes([path], 64)


def test_a_cloud_of_fewer_points_than_asked_for_names_the_field_and_the_file(tmp_path):
    path = tmp_path / "few.npy"
    np.save(path, np.random.default_rng(0).random((10, 3)))
    with pytest.raises(FieldError) as caught:
        load_shapes([path], 64)
    assert (caught.value.field, caught.value.value) == ("points", 64)
    assert str(caught.value) == (
        f"points=64: {path}: 10 points, fewer than asked for; ask for 10 or fewer"
    )
    assert load_shapes([path], 10).shape == (1, 10, 3)  # as many as it holds: taken whole


def test_shape_errors_name_the_file(tmp_path):
    with pytest.raises(MdError, match="no shapes"):
        find_shapes(tmp_path)
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(MdError, match=r"bad\.obj"):
        load_shapes([bad], 64)
    truncated = tmp_path / "truncated.npy"
    np.save(truncated, np.random.default_rng(0).random((10, 3)))
    truncated.write_bytes(truncated.read_bytes()[:100])
    with pytest.raises(MdError, match=r"truncated\.npy: unreadable \.npy file"):
        load_shapes([truncated], 8)
    with pytest.raises(MdError, match=r"truncated\.npy: not a folder"):
        find_shapes(truncated)
    points_only = tmp_path / "points.obj"
    points_only.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MdError, match=r"points\.obj: .*(no faces|zero faces|point cloud)"):
        load_shapes([points_only], 64)


def test_a_file_that_is_no_npy_is_not_taken_for_a_pickle(tmp_path):
    """numpy reads any file without the .npy header as a pickle, and says the file holds
    pickled data: random bytes are not that."""
    path = tmp_path / "garbage.npy"
    path.write_bytes(np.random.default_rng(49).bytes(3000))
    with pytest.raises(MdError) as caught:
        load_shapes([path], 8)
    assert str(caught.value) == (
        f"{path}: not a readable .npy file: it lacks the header numpy.save writes (binary "
        "garbage, or another format renamed .npy)"
    )
