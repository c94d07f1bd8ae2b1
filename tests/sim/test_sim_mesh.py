"""Tests of the structured tet-mesh generators (bro_console.sim.mesh)."""

import numpy as np
import pytest

from bro_console.sim.mesh import TetMesh, box_mesh, cylinder_mesh, ellipsoid_mesh, ellipsoid_volume

CASES = {
    "box": (lambda t: box_mesh(0.10, 0.08, 0.012, t), 0.10 * 0.08 * 0.012, 1e-9, 1e-9),
    "cylinder": (lambda t: cylinder_mesh(0.10, 0.012, t), np.pi * 0.05**2 * 0.012, 0.03, 0.01),
    "ellipsoid": (lambda t: ellipsoid_mesh(0.10, 0.6, 0.012, t), ellipsoid_volume(0.10, 0.6, 0.012), 0.08, 0.03),
    "ellipsoid_narrow": (
        lambda t: ellipsoid_mesh(0.075, 0.3, 0.015, t),
        ellipsoid_volume(0.075, 0.3, 0.015),
        0.08,
        0.05,
    ),
}
TARGETS = (500, 2000)


@pytest.fixture(scope="module", params=[(c, t) for c in CASES for t in TARGETS], ids=lambda p: f"{p[0]}-{p[1]}")
def case(request):
    name, target = request.param
    make, volume, tol500, tol2000 = CASES[name]
    return make(target), target, volume, tol500 if target == 500 else tol2000


def test_tet_count_near_target(case):
    mesh, target, _, _ = case
    assert 0.75 * target <= mesh.n_tets <= 1.25 * target


def test_positive_volumes_and_sane_quality(case):
    mesh, _, _, _ = case
    assert np.all(mesh.volumes() > 0.0)
    q = mesh.quality()
    assert q.min_dihedral_deg > 3.0
    assert q.min_mean_ratio > 0.1
    assert q.mean_mean_ratio > 0.35


def test_total_volume_matches_analytic(case):
    mesh, _, volume, tol = case
    assert mesh.volumes().sum() == pytest.approx(volume, rel=tol)
    assert mesh.volumes().sum() <= volume * (1 + 1e-9)  # inscribed polygon + chords of a concave top


def test_surface_is_watertight_with_outward_normals(case):
    mesh, _, _, _ = case
    faces = mesh.surface_faces()
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    # Directed edges appear once each way on a consistently oriented closed surface.
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert np.unique(directed, axis=0).shape[0] == directed.shape[0]
    # Divergence theorem: sum over faces of (centroid . n) area / 3 is the enclosed volume, > 0 if outward.
    x = mesh.nodes[faces]
    n = 0.5 * np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    enclosed = np.einsum("ij,ij->", x.mean(axis=1), n) / 3.0
    assert enclosed == pytest.approx(mesh.volumes().sum(), rel=1e-9)
    assert mesh.surface_faces() is faces  # cached


def test_bottom_nodes_cover_the_footprint(case):
    mesh, _, _, _ = case
    bottom = mesh.bottom_nodes()
    assert np.all(mesh.nodes[bottom, 2] == 0.0)
    assert np.all(mesh.nodes[:, 2] >= 0.0)
    faces = mesh.surface_faces()
    x = mesh.nodes[faces]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    down = n[:, 2] < -0.999 * np.linalg.norm(n, axis=1)
    # The downward faces are exactly the faces on z = 0.
    assert np.array_equal(np.unique(faces[down]), bottom)
    footprint = np.isin(np.arange(mesh.n_nodes), bottom)
    assert np.all(footprint[faces[down]])


def test_generators_are_deterministic():
    for make, _, _, _ in CASES.values():
        a, b = make(500), make(500)
        assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.tets, b.tets)


def test_quality_of_a_known_tet():
    mesh = TetMesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), np.array([[0, 1, 2, 3]]))
    q = mesh.quality()
    assert q.min_dihedral_deg == pytest.approx(np.degrees(np.arccos(1 / np.sqrt(3))))
    assert q.mean_dihedral_deg == pytest.approx((3 * 90 + 3 * np.degrees(np.arccos(1 / np.sqrt(3)))) / 6)
    assert mesh.volumes()[0] == pytest.approx(1 / 6)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: box_mesh(-0.1, 0.08, 0.012, 500), "length_m"),
        (lambda: cylinder_mesh(0.1, float("nan"), 500), "thickness_m"),
        (lambda: ellipsoid_mesh(0.1, 1.5, 0.012, 500), "aspect"),
        (lambda: box_mesh(0.1, 0.08, 0.012, 3), "target_tets"),
        (lambda: TetMesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), np.array([[0, 2, 1, 3]])), "positively"),
        (lambda: TetMesh(np.zeros((4, 2)), np.array([[0, 1, 2, 3]])), "nodes"),
    ],
)
def test_bad_input_raises_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()
