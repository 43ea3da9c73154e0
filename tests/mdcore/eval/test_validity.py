"""Valid samples: watertight, one main component, inside the grid's hull; and their share."""

import numpy as np
import pytest
import trimesh

from mdcore.eval.validity import (
    FAILURES,
    MAIN_SHARE,
    failures,
    main_component_share,
    valid_share,
)
from mdcore.geometry.mesh import Mesh


def box(extents, at=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents).apply_translation(at)


def fragmented_box() -> trimesh.Trimesh:
    """A 0.5-box and, apart from it, a small box holding 10% of the whole area."""
    main = box((0.5, 0.5, 0.5), (-0.15, 0.0, 0.0))
    side = np.sqrt(main.area / 9 / 6)  # its area a ninth of the main box's
    return trimesh.util.concatenate([main, box((side,) * 3, (0.3, 0.0, 0.0))])


def open_box() -> trimesh.Trimesh:
    closed = box((0.8, 0.8, 0.8))
    return trimesh.Trimesh(closed.vertices, closed.faces[1:], process=False)


#: name -> (mesh, the failures it has)
MESHES = {
    "closed": (box((0.8, 0.8, 0.8)), ()),
    "open": (open_box(), ("open",)),
    "fragmented": (fragmented_box(), ("fragmented",)),
    "outside": (box((1.2, 0.5, 0.5)), ("outside",)),  # reaches x = 0.6
    "on the hull": (box((1.0, 1.0, 1.0)), ()),  # [-0.5, 0.5]^3 exactly: inside
}


@pytest.mark.parametrize("name", MESHES)
def test_each_check_on_a_hand_made_mesh(name):
    mesh, expected = MESHES[name]
    assert failures(Mesh.from_trimesh(mesh)) == expected


def test_the_main_component_share_is_the_largest_components_area_share():
    assert main_component_share(fragmented_box()) == pytest.approx(0.9)
    assert main_component_share(box((0.3, 0.3, 0.3))) == 1.0
    # faces that share no edge are components of their own, the last face included
    two = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [7, 0, 0], [5, 1, 0]],
                          [[0, 1, 2], [3, 4, 5]], process=False)  # fmt: skip
    assert main_component_share(two) == pytest.approx(2 / 3)
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    assert main_component_share(flat) == 0.0  # no area: nothing to be a main part of
    assert MAIN_SHARE > 0.9


def test_a_mesh_failing_several_checks_lists_each_once():
    far = trimesh.util.concatenate([open_box(), box((0.2, 0.2, 0.2), (0.7, 0.0, 0.0))])
    assert failures(Mesh.from_trimesh(far)) == ("open", "fragmented", "outside")


def test_valid_share_counts_valid_meshes_and_each_failure():
    found = [(), (), ("open",), ("open", "outside"), ("fragmented",)]
    share = valid_share(found, 200, 0)
    assert (share.count, share.total) == (2, 5)
    assert share.share.value == pytest.approx(0.4)
    assert share.share.low <= 0.4 <= share.share.high
    assert share.failed == {"open": 2, "fragmented": 1, "outside": 1}
    assert list(share.failed) == list(FAILURES)
