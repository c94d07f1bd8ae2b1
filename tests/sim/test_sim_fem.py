"""Tests of the quasi-static Neo-Hookean solver (bro_console.sim.fem, bro_console.sim.fem_material).

The checks FEM codes are tested with: finite-difference gradient and Hessian, the analytic eigensystem
against the closed-form dP/dF, a homogeneous uniaxial-stress patch test against the analytic
compressible Neo-Hookean answer, no inverted element under large deformation, contact, exact pins,
convergence residual, and failures that raise instead of returning a wrong shape.
"""

import numpy as np
import pytest
from scipy.optimize import brentq

from bro_console.sim.errors import SimulationError
from bro_console.sim.fem import NeoHookeanMaterial, QuasiStaticSolver, SolverSettings, linear_path
from bro_console.sim.fem_material import (
    element_energies,
    element_gradients,
    element_hessians,
    shape_gradients,
)
from bro_console.sim.fem_step import max_feasible_step
from bro_console.sim.mesh import box_mesh

MU, LAM = 345.0, 3103.0
NO_GRAVITY = SolverSettings(gravity_m_s2=(0.0, 0.0, 0.0), contact_stiffness_n_per_m=0.0)


def random_elements(n, seed, strain=0.25):
    """n separate well-shaped tets (positively oriented) and a random deformation of each with det F > 0."""
    rng = np.random.default_rng(seed)
    regular = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]])
    rest = 0.01 * (regular[None] + 0.15 * rng.normal(size=(n, 4, 3)))
    f = np.eye(3) + strain * rng.normal(size=(n, 3, 3))
    f[np.linalg.det(f) < 0.2] = np.eye(3) * 1.1  # keep every tet comfortably un-inverted
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q[np.linalg.det(q) < 0] *= -1
    deformed = np.einsum("tij,taj->tai", q @ f, rest) + 0.003 * rng.normal(size=(n, 1, 3))
    tets = np.arange(4 * n).reshape(n, 4)
    g, vol = shape_gradients(rest)
    return deformed.reshape(-1, 3), tets, g, vol, rest


def central_difference(fun, x, h):
    """d fun / d x by central differences: fun maps an array shaped like x to an array (or scalar)."""
    columns = []
    for k in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp.flat[k] += h
        xm.flat[k] -= h
        columns.append((np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2 * h))
    return np.stack(columns, axis=-1)


def closed_form_stress_derivative(f):
    """dP_ij/dF_kl = mu d_ik d_jl + (mu - lam ln J) Finv_jk Finv_li + lam Finv_ji Finv_lk (independent reference)."""
    finv = np.linalg.inv(f)
    log_j = np.log(np.linalg.det(f))
    eye = np.eye(3)
    c = MU * np.einsum("ik,jl->ijkl", eye, eye)[None]
    c = c + (MU - LAM * log_j)[:, None, None, None, None] * np.einsum("tjk,tli->tijkl", finv, finv)
    return c + LAM * np.einsum("tji,tlk->tijkl", finv, finv)


def test_material_lame_parameters_and_validation():
    m = NeoHookeanMaterial(1000.0, 0.45)
    assert m.mu == pytest.approx(1000.0 / 2.9)
    assert m.lam == pytest.approx(1000.0 * 0.45 / (1.45 * 0.1))
    for kwargs, name in [({"youngs_modulus_pa": -1.0}, "youngs"), ({"youngs_modulus_pa": 1.0, "poisson_ratio": 0.5}, "poisson")]:
        with pytest.raises(ValueError, match=name):
            NeoHookeanMaterial(**kwargs)


def test_element_gradient_matches_central_differences():
    x, tets, g, vol, _ = random_elements(40, seed=0)
    grad = element_gradients(x, tets, g, vol, MU, LAM).reshape(-1)
    fd = central_difference(lambda y: element_energies(y, tets, g, vol, MU, LAM).sum(), x, 1e-7)
    assert np.abs(fd - grad).max() < 1e-5 * np.abs(grad).max()


def test_exact_element_hessian_matches_central_differences():
    x, tets, g, vol, _ = random_elements(40, seed=1)
    hess = element_hessians(x, tets, g, vol, MU, LAM, project=False)
    # Tets share no nodes, so d(gradient of tet t)/dx of tet t's own nodes is its Hessian.
    full = central_difference(lambda y: element_gradients(y, tets, g, vol, MU, LAM).reshape(-1), x, 1e-7)
    fd = np.stack([full[12 * t : 12 * t + 12, 12 * t : 12 * t + 12] for t in range(len(tets))])
    assert np.abs(fd - hess).max() < 1e-5 * np.abs(hess).max()


def to_nodal(c, g, vol):
    """Element Hessians (T, 12, 12) from dP/dF (T, 3, 3, 3, 3): V G_a^T dP/dF G_b."""
    return vol[:, None, None] * np.einsum("tijkl,taj,tbl->taibk", c, g, g).reshape(-1, 12, 12)


@pytest.mark.parametrize("case", ["random", "rest", "repeated_singular_values"])
def test_hessians_match_the_closed_form_and_its_eigenvalue_clamp(case):
    """Exact kernel = closed-form dP/dF; projected kernel = numerically clamped eigenvalues of dP/dF."""
    x, tets, g, vol, rest = random_elements(30, seed=2, strain=0.35)
    if case != "random":  # degenerate singular values: F = I, and F = R diag(1.2, 1.2, 0.8)
        f = np.eye(3) if case == "rest" else np.diag([1.2, 1.2, 0.8])
        q, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        x = np.einsum("ij,taj->tai", q @ f, rest).reshape(-1, 3)
    c = closed_form_stress_derivative(np.einsum("tai,taj->tij", x.reshape(-1, 4, 3), g))
    reference = to_nodal(c, g, vol)
    scale = np.abs(reference).max()
    assert np.abs(element_hessians(x, tets, g, vol, MU, LAM, project=False) - reference).max() < 1e-10 * scale
    values, vectors = np.linalg.eigh(c.reshape(-1, 9, 9))
    clamped = np.einsum("tim,tm,tjm->tij", vectors, np.maximum(values, 0.0), vectors).reshape(c.shape)
    projected = element_hessians(x, tets, g, vol, MU, LAM, project=True)
    assert np.abs(projected - to_nodal(clamped, g, vol)).max() < 1e-9 * scale


def test_projected_hessian_is_psd_and_only_adds_stiffness():
    x, tets, g, vol, _ = random_elements(200, seed=4, strain=0.35)
    exact = element_hessians(x, tets, g, vol, MU, LAM, project=False)
    projected = element_hessians(x, tets, g, vol, MU, LAM, project=True)
    scale = np.abs(exact).max(axis=(1, 2))[:, None]
    assert np.all(np.linalg.eigvalsh(projected) >= -1e-10 * scale)
    assert np.all(np.linalg.eigvalsh(projected - exact) >= -1e-10 * scale)
    f = np.einsum("tai,taj->tij", x.reshape(-1, 4, 3), g)
    psd = np.linalg.eigvalsh(closed_form_stress_derivative(f).reshape(-1, 9, 9)).min(axis=1) >= 0.0
    assert 0 < psd.sum() < psd.size  # the sample covers both cases
    assert np.abs(projected[psd] - exact[psd]).max() < 1e-9 * scale.max()


def test_total_gradient_with_gravity_and_contact_matches_central_differences():
    mesh = box_mesh(0.03, 0.02, 0.01, 120)
    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0), SolverSettings(contact_stiffness_n_per_m=50.0))
    rng = np.random.default_rng(5)
    x = mesh.nodes + 0.0005 * rng.normal(size=mesh.nodes.shape)
    x[:, 2] -= 0.0003  # part of the bottom below the floor
    pinned = np.array([0, 1, 2])
    grad = solver.gradient(x, pinned)
    fd = central_difference(lambda y: solver.energy(y, pinned), x, 1e-8).reshape(grad.shape)
    assert np.abs(fd - grad).max() < 1e-5 * np.abs(grad).max()


def uniaxial_lateral_stretch(stretch, mu, lam):
    """Lateral stretch t of compressible Neo-Hookean under uniaxial stress: mu t^2 - mu + lam ln(stretch t^2) = 0."""
    return brentq(lambda t: mu * t * t - mu + lam * np.log(stretch * t * t), 0.3, 1.5)


def test_uniaxial_stress_patch_test_matches_the_analytic_answer():
    """All boundary nodes on the analytic uniaxial-stress deformation F = diag(l, t, t): the interior must
    follow it exactly, the reactions on the lateral faces must vanish and the end-face force must be the
    analytic nominal stress P11 = mu (l - 1/l) + lam ln(l t^2) / l times the reference area."""
    length, width, height = 0.03, 0.02, 0.02
    mesh = box_mesh(length, width, height, 1500)
    material = NeoHookeanMaterial(1000.0, 0.45)
    mu, lam = material.mu, material.lam
    stretch = 1.3
    t = uniaxial_lateral_stretch(stretch, mu, lam)
    f = np.diag([stretch, t, t])
    boundary = np.unique(mesh.surface_faces())
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary)
    assert interior.size > 10
    solver = QuasiStaticSolver(mesh, material, NO_GRAVITY)
    result = solver.solve(boundary, mesh.nodes[boundary] @ f.T, mesh.nodes)
    assert result.residual_n < NO_GRAVITY.tol_residual_n
    assert np.abs(result.positions[interior] - mesh.nodes[interior] @ f.T).max() < 1e-9
    reaction = solver.gradient(result.positions, boundary)  # pinned-node gradient = force the pins apply
    end = np.isclose(mesh.nodes[:, 0], length / 2)
    nominal = mu * (stretch - 1 / stretch) + lam * np.log(stretch * t * t) / stretch
    assert reaction[end, 0].sum() == pytest.approx(nominal * width * height, rel=1e-6)
    assert np.abs(reaction[:, 1:]).max() < 1e-6 * abs(nominal) * width * height
    # The lateral contraction of the unconstrained material is substantial, so the test discriminates.
    assert t < 0.9


def test_slender_bar_stretch_contracts_like_the_analytic_uniaxial_answer():
    """Ends clamped, lateral faces free: the bar's mid-section contracts by the analytic t within 1.5 %."""
    length, side = 0.16, 0.02
    mesh = box_mesh(length, side, side, 2000)
    material = NeoHookeanMaterial(1000.0, 0.45)
    stretch = 1.2
    solver = QuasiStaticSolver(mesh, material, NO_GRAVITY)
    x0 = mesh.nodes[:, 0]
    left, right = np.flatnonzero(np.isclose(x0, -length / 2)), np.flatnonzero(np.isclose(x0, length / 2))
    pinned = np.concatenate([left, right])
    target = mesh.nodes[pinned].copy()
    target[:, 0] *= stretch
    frames = solver.solve_trajectory(pinned, linear_path(mesh.nodes[pinned], target), 4, mesh.nodes)
    x = frames[-1].positions
    middle = np.abs(x0) < 0.1 * length
    width = x[middle, 1].max() - x[middle, 1].min()
    t = uniaxial_lateral_stretch(stretch, material.mu, material.lam)
    assert width / side == pytest.approx(t, rel=0.015)
    assert all(f.inverted_elements == 0 for f in frames)


def rotate_about_hinge(points, angle, hinge_x):
    """Rotate (k, 3) points about the line x = hinge_x, z = 0 (along y) by angle, lifting x > hinge_x up."""
    d, z = points[:, 0] - hinge_x, points[:, 2]
    out = points.copy()
    out[:, 0] = hinge_x + d * np.cos(angle) - z * np.sin(angle)
    out[:, 2] = d * np.sin(angle) + z * np.cos(angle)
    return out


@pytest.fixture(scope="module")
def retraction():
    """A box lifted 90 degrees about a hinge at x = 0: bottom of the left half pinned, far edge grasped."""
    mesh = box_mesh(0.10, 0.08, 0.012, 600)
    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0))
    x = mesh.nodes
    bottom = mesh.bottom_nodes()
    discs = bottom[x[bottom, 0] < -0.01]
    grasp = np.flatnonzero(x[:, 0] > 0.045)
    pinned = np.concatenate([discs, grasp])
    rest = solver.solve(discs, x[discs], x)
    frames = solver.solve_trajectory(
        pinned,
        lambda s: np.vstack([x[discs], rotate_about_hinge(x[grasp], s * np.pi / 2, 0.0)]),
        10,
        rest.positions,
    )
    return mesh, solver, rest, frames, pinned, np.vstack([x[discs], rotate_about_hinge(x[grasp], np.pi / 2, 0.0)])


def test_retraction_never_inverts_a_tet_and_converges(retraction):
    mesh, solver, rest, frames, _, _ = retraction
    assert len(frames) == 10
    for frame in [rest, *frames]:
        assert frame.positions.shape == (mesh.n_nodes, 3)
        assert frame.inverted_elements == 0
        assert frame.min_jacobian > 0.0
        assert frame.residual_n < solver.settings.tol_residual_n
        assert solver.min_jacobian(frame.positions) == frame.min_jacobian


def test_retraction_holds_pins_exactly_and_lifts_the_flap(retraction):
    mesh, _, _, frames, pinned, target = retraction
    end = frames[-1].positions
    assert np.array_equal(end[pinned], target)
    lifted = mesh.nodes[:, 0] > 0.02
    assert end[lifted, 2].mean() > 0.02  # the flap stands up
    # the attached half stays on the floor
    assert np.abs(end[mesh.nodes[:, 0] < -0.02, 2] - mesh.nodes[mesh.nodes[:, 0] < -0.02, 2]).max() < 2e-3


def test_gravity_and_floor_contact_of_a_slab_held_at_one_end():
    """One end face lifted 2 cm and held; the rest sags under gravity onto the floor and must not sink."""
    mesh = box_mesh(0.10, 0.04, 0.01, 500)
    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0))
    held = np.flatnonzero(np.isclose(mesh.nodes[:, 0], -0.05))
    target = mesh.nodes[held] + np.array([0.0, 0.0, 0.02])
    frames = solver.solve_trajectory(held, linear_path(mesh.nodes[held], target), 5, mesh.nodes)
    x = frames[-1].positions
    free = np.setdiff1d(np.arange(mesh.n_nodes), held)
    weight = solver.node_mass_kg.sum() * 9.81
    assert x[free, 2].min() >= -weight / solver.settings.contact_stiffness_n_per_m
    far = mesh.nodes[:, 0] > 0.04
    assert x[far, 2].min() < 1e-4  # the far end rests on the floor
    assert x[held, 2].min() > x[far, 2].max()  # and lies below the held end
    assert frames[-1].inverted_elements == 0 and frames[-1].residual_n < 1e-5


def test_solves_are_deterministic(retraction):
    mesh, solver, rest, frames, pinned, target = retraction
    again = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0)).solve(pinned, target, frames[-2].positions)
    once_more = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0)).solve(pinned, target, frames[-2].positions)
    assert np.array_equal(again.positions, once_more.positions)


def test_end_state_does_not_depend_on_the_number_of_load_steps(retraction):
    mesh, solver, rest, frames, pinned, target = retraction
    x = mesh.nodes
    discs = pinned[: pinned.size - np.count_nonzero(x[:, 0] > 0.045)]
    grasp = np.flatnonzero(x[:, 0] > 0.045)
    coarse = solver.solve_trajectory(
        pinned,
        lambda s: np.vstack([x[discs], rotate_about_hinge(x[grasp], s * np.pi / 2, 0.0)]),
        4,
        rest.positions,
    )
    assert np.abs(coarse[-1].positions - frames[-1].positions).max() < 1e-5


def test_pinned_nan_and_non_convergence_raise_simulation_error():
    mesh = box_mesh(0.05, 0.04, 0.01, 200)
    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0), SolverSettings(max_newton_iters=2))
    pinned = mesh.bottom_nodes()[:5]
    bad = mesh.nodes[pinned].copy()
    bad[0, 0] = np.nan
    with pytest.raises(SimulationError, match="NaN"):
        solver.solve(pinned, bad, mesh.nodes)
    far = mesh.nodes[pinned] + np.array([0.0, 0.0, 0.05])
    with pytest.raises(SimulationError, match="no convergence"):
        solver.solve(pinned, far, mesh.nodes)
    inverted = mesh.nodes.copy()
    inverted[:, 2] *= -1
    with pytest.raises(SimulationError, match="inverted"):
        solver.solve(pinned, inverted[pinned], inverted)


def test_bad_shapes_raise_value_error_naming_the_argument():
    mesh = box_mesh(0.05, 0.04, 0.01, 200)
    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0))
    with pytest.raises(ValueError, match="pinned_positions"):
        solver.solve(np.array([0, 1]), np.zeros((3, 3)), mesh.nodes)
    with pytest.raises(ValueError, match="initial"):
        solver.solve(np.array([0, 1]), mesh.nodes[:2], mesh.nodes[:-1])
    with pytest.raises(ValueError, match="pinned"):
        solver.solve(np.array([0, 0]), mesh.nodes[:2], mesh.nodes)
    with pytest.raises(ValueError, match="n_steps"):
        solver.solve_trajectory(np.array([0]), lambda s: mesh.nodes[:1], 0, mesh.nodes)
    with pytest.raises(ValueError, match="tol_residual_n"):
        SolverSettings(tol_residual_n=0.0)


def test_max_feasible_step_finds_the_first_inversion():
    x, tets, _, _, _ = random_elements(60, seed=7)
    rng = np.random.default_rng(8)
    alphas = np.linspace(0.0, 4.0, 4001)
    for _ in range(20):
        dx = 0.01 * rng.normal(size=x.shape)
        step = max_feasible_step(x, dx, tets, 4.0)
        e = x[tets][None] + alphas[:, None, None, None] * dx[tets][None]
        det = np.linalg.det(e[:, :, 1:] - e[:, :, :1])  # (alphas, T)
        bad = np.flatnonzero((det <= 0).any(axis=1))
        if bad.size == 0:
            assert step == np.inf
        else:
            first = alphas[bad[0]]
            assert first - 1e-3 <= step <= first
    # Collapsing every tet onto its first node: a triple root at a = 1, found from below to within the
    # cube root of rounding; a translation never inverts.
    collapse = x[tets[:, :1]].repeat(4, axis=1).reshape(-1, 3) - x
    assert 1.0 - 1e-5 < max_feasible_step(x, collapse, tets, 4.0) <= 1.0
    assert max_feasible_step(x, np.ones_like(x), tets, 4.0) == np.inf


def test_edge_cases_every_node_pinned_and_no_pin_at_all():
    mesh = box_mesh(0.05, 0.04, 0.01, 200)
    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0))
    everything = np.arange(mesh.n_nodes)
    result = solver.solve(everything, mesh.nodes * 1.01, mesh.nodes)
    assert np.array_equal(result.positions, mesh.nodes * 1.01) and result.residual_n == 0.0
    # A free slab settles on the floor under its own weight: frictionless, so only the floor holds it.
    free = solver.solve(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), mesh.nodes)
    assert free.residual_n < 1e-5 and free.inverted_elements == 0
    assert -1e-5 < free.positions[:, 2].min() < 0.0
    assert free.positions[:, 2].max() < mesh.nodes[:, 2].max()  # compressed by its weight
    assert np.allclose(free.positions[:, :2].mean(axis=0), mesh.nodes[:, :2].mean(axis=0), atol=1e-9)
