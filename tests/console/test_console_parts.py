"""The console's parts without a browser: view validation, geometry, colours, token, scene updates."""

from __future__ import annotations

import dataclasses
import queue

import numpy as np
import pytest

from bro_console.console import geometry
from bro_console.console import view_state as vs
from bro_console.console.access import SessionRegistry, new_token, operator_url
from bro_console.console.demo_view import box_mesh, demo_view
from bro_console.console.layers import colorbar_image, colorize, layer_style


def test_console_view_rejects_bad_input_naming_the_argument() -> None:
    view = demo_view()
    with pytest.raises(ValueError, match="posterior_std"):
        dataclasses.replace(view, layers={**view.layers, vs.POSTERIOR_STD: np.zeros(5)})
    with pytest.raises(ValueError, match="acquisition_index"):
        dataclasses.replace(view, acquisition_index=900)
    with pytest.raises(ValueError, match="unit vector"):
        dataclasses.replace(view, retraction_plane=(1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="tissue faces"):
        dataclasses.replace(view, tissue_faces=view.tissue_faces + len(view.tissue_vertices))
    with pytest.raises(ValueError, match="incision_candidates"):
        dataclasses.replace(view, incision_candidates=np.array([-1]))
    with pytest.raises(ValueError, match="cloud_colors"):
        dataclasses.replace(view, cloud_colors=np.zeros((3, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="pending_gate"):
        dataclasses.replace(view, pending_gate="suture")
    with pytest.raises(ValueError, match="latest_step"):
        dataclasses.replace(view, step=3, latest_step=2)
    assert view.newest_step == view.step == 0
    with pytest.raises(ValueError, match="mode"):
        dataclasses.replace(view, mode="manual")
    with pytest.raises(ValueError, match="auprc"):
        dataclasses.replace(view, auprc=1.5)
    half = dataclasses.replace(view, layers={vs.POSTERIOR_MEAN: np.full(900, 0.5)})
    certain = dataclasses.replace(view, layers={vs.POSTERIOR_MEAN: (np.arange(900) % 2).astype(float)})
    assert np.isclose(half.map_entropy_bits, 1.0) and certain.map_entropy_bits < 1e-9
    assert dataclasses.replace(view, layers={vs.POSTERIOR_STD: np.ones(900)}).map_entropy_bits is None


def test_console_star_mesh_is_closed_and_flat() -> None:
    import trimesh

    v, f = geometry.star_mesh(0.01, thickness=0.002)
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert np.isclose(np.ptp(v[:, 2]), 0.002) and np.isclose(np.abs(v[:, :2]).max(), 0.01)


def test_console_ray_hits_box_top_and_picks_query_point_below() -> None:
    v, f = box_mesh((0.10, 0.08, 0.012))
    hit = geometry.ray_mesh_hit(np.array([0.01, 0.02, 1.0]), np.array([0.0, 0.0, -1.0]), v, f)
    assert np.allclose(hit, [0.01, 0.02, 0.012])
    assert geometry.ray_mesh_hit(np.array([0.2, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), v, f) is None
    query = demo_view().query_points
    target = 465
    top = query[target] + [0.0, 0.0, 0.012]
    eye = np.array([0.0, -0.12, 0.15])
    picked = geometry.pick_query_point(eye, top - eye, query, v, f)
    assert picked == target
    # Outside the tissue the ray lands on the grid plane; far outside the grid nothing is picked.
    corner = query[0]
    assert geometry.pick_query_point(eye, corner - eye, query, v, f) == 0
    assert geometry.pick_query_point(eye, np.array([0.5, 0.5, 0.0]) - eye, query, v, f) is None
    assert geometry.pick_query_point(eye, np.array([0.0, 0.0, 1.0]), query, v, f) is None


def test_console_lifted_polygon_and_hinge_quad() -> None:
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    poly = geometry.half_plane_polygon(lo, hi, (1.0, 0.0, 0.5))  # lifted: x >= 0.5
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    assert np.isclose(area, 1.0) and np.all(x >= 0.5 - 1e-12)
    assert len(geometry.half_plane_polygon(lo, hi, (1.0, 0.0, 2.0))) == 0
    assert len(geometry.fan_triangles(len(poly))) == len(poly) - 2
    a, b = np.cos(0.3), np.sin(0.3)
    verts, faces = geometry.hinge_quad(lo, hi, (a, b, 0.2), 0.05, 0.0)
    assert np.allclose(verts[:, :2] @ [a, b], 0.2) and np.allclose(np.ptp(verts[:, 2]), 0.05)
    assert geometry.hinge_quad(lo, hi, (1.0, 0.0, 3.0), 0.05, 0.0) is None
    rings = geometry.ring_segments(np.array([[0.0, 0.0, 0.0]]), np.array([0.01]), n=16)
    assert rings.shape == (16, 2, 3) and np.allclose(np.linalg.norm(rings[..., :2], axis=-1), 0.01)


def test_console_layer_colours_and_legend() -> None:
    style = layer_style(vs.POSTERIOR_MEAN)
    colours = colorize(style, np.array([0.0, 0.5, 1.0, 2.0]))
    assert colours.dtype == np.uint8 and colours.shape == (4, 3)
    assert np.array_equal(colours[2], colours[3])  # clipped to the fixed [0, 1] range
    auto = colorize(layer_style(vs.ACQUISITION), np.array([3.0, 4.0]))
    assert not np.array_equal(auto[0], auto[1])  # auto-scaled
    assert layer_style("my_layer").label == "My layer"
    image = colorbar_image(style, np.array([0.0, 1.0]))
    assert image.shape == (72, 320, 3) and image.std() > 20


def test_console_token_and_gate_checks() -> None:
    from bro_console.console.app import Console
    from bro_console.console.scene import SceneOptions

    token = new_token()
    assert len(token) == 43 and token != new_token()
    assert operator_url("127.0.0.1", 8080, token) == f"http://127.0.0.1:8080/?token={token}"
    with pytest.raises(ValueError, match="token"):
        SessionRegistry("short")
    app = Console(on_command=queue.Queue().put, port=0, print_url=False, token=token,
                  scene_options=SceneOptions(environment_map=None))
    try:
        gate = app.gate
        assert gate.check(token) and gate.check(f" {token}\n")
        assert not gate.check(token[:-1]) and not gate.check("")
        assert not gate.is_operator(0) and gate.operator_ids == frozenset()
    finally:
        app.stop()


def test_console_scene_updates_in_place() -> None:
    from bro_console.console.app import Console
    from bro_console.console.scene import SceneOptions

    app = Console(on_command=queue.Queue().put, port=0, print_url=False,
                  scene_options=SceneOptions(environment_map=None))
    try:
        app.show(demo_view(0))
        handles = app.scene.handles
        tissue, heat = handles.tissue, handles.heat_map
        bare = dataclasses.replace(demo_view(1), acquisition_index=None, retraction_plane=None,
                                   lifted_mask=None, camera=None, cloud_points=None)
        app.show(bare)
        assert app.scene.handles.tissue is tissue and app.scene.handles.heat_map is heat
        assert not handles.star.visible and not handles.hinge.visible and not handles.camera.visible
        assert not handles.cloud.visible and not handles.grasp.visible and not handles.pull_arrow.visible
        view = demo_view(2)
        app.show(view)
        assert handles.star.visible and handles.hinge.visible and handles.lifted_region.visible
        assert not handles.cloud.visible  # the observed cloud is off by default
        # The lifted region is bounded by the tissue, not the whole surface.
        xy = np.asarray(handles.lifted_region.vertices)[:, :2]
        assert np.all(xy >= view.tissue_vertices[:, :2].min(axis=0) - 1e-6)
        assert np.all(xy <= view.tissue_vertices[:, :2].max(axis=0) + 1e-6)
        # The goal shape as a ghost: the lifted side rotated 90 deg about the hinge (core.retraction.goal_shape).
        from bro_console.core.retraction import RetractionPlane, goal_shape

        a, b, c = view.retraction_plane
        assert handles.goal_ghost.visible
        np.testing.assert_allclose(handles.goal_ghost.vertices,
                                   goal_shape(view.tissue_vertices, RetractionPlane((a, b), c)), atol=1e-6)
        grasp = np.array([*view.query_points[view.acquisition_index, :2], 0.01])
        app.show(dataclasses.replace(view, grasp_point=grasp))
        assert handles.grasp.visible and np.allclose(handles.grasp.position, grasp)
        assert "mm" in handles.star_label.text and handles.pull_arrow.visible
        assert np.allclose(handles.star.position[:2], view.query_points[view.acquisition_index, :2])
        assert handles.star.position[2] > 0.012  # above the tissue's top
        expected = colorize(layer_style(vs.POSTERIOR_MEAN), view.layers[vs.POSTERIOR_MEAN])
        assert np.array_equal(app.scene.heat_map_colors, expected)
        with pytest.raises(ValueError, match="name must be one of"):
            app.scene.set_layer("no_such_layer")
    finally:
        app.stop()


def test_console_keeps_only_the_steps_the_inspector_draws() -> None:
    """The inspector's history (step -> layers) holds the last INSPECTOR_STEPS steps shown, not every step of
    a long run; the metrics plot keeps one small row per step."""
    from bro_console.console.app import Console
    from bro_console.console.panels import INSPECTOR_STEPS
    from bro_console.console.scene import SceneOptions

    app = Console(on_command=queue.Queue().put, port=0, print_url=False,
                  scene_options=SceneOptions(environment_map=None))
    try:
        views = [demo_view(step, subdivisions=0) for step in range(INSPECTOR_STEPS + 5)]
        for view in views:
            app.show(view)
        history = app.inspector_history()  # what every operator panel's inspector reads
        assert sorted(history) == [v.step for v in views[-INSPECTOR_STEPS:]]
        for view in views[-INSPECTOR_STEPS:]:
            assert history[view.step].keys() == view.layers.keys()
            assert all(np.array_equal(history[view.step][n], v) for n, v in view.layers.items())
        assert app.metrics_steps() == [v.step for v in views]
    finally:
        app.stop()


def test_console_view_from_step_record() -> None:
    from bro_console.console.from_record import view_from_record
    from bro_console.records import LabelCounts, Proposal, StepRecord, rng_state

    rng = np.random.default_rng(3)
    g = np.arange(10) * 0.005
    query = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    n = len(query)
    probabilities = np.full((4, n, 3), [0.7, 0.2, 0.1])
    probabilities[:3, 5] = [0.1, 0.8, 0.1]   # 3 of 4 members vote "attached" at point 5
    probabilities[:, 7] = [0.1, 0.1, 0.8]    # everyone says occluded at point 7
    mu = np.clip(rng.uniform(0, 1, n), 0, 1)
    cov = np.diag(np.full(n, 0.04))
    record = StepRecord(
        index=4, cloud=rng.uniform(0, 0.05, (50, 3)), probabilities=probabilities,
        observations=LabelCounts.from_labels(query[:3], np.array([0, 1, 0])),
        sbhm_state={"mean": np.zeros(n + 1), "precision": np.eye(n + 1)}, mu_f=mu, sigma_f=cov,
        proposal=Proposal(12, np.array([0.0, 2.0, 0.05]), np.array([1, 2])), rng_state=rng_state(rng))
    verts, faces = box_mesh((0.04, 0.04, 0.01), subdivisions=0)
    view = view_from_record(record, query_points=query, tissue_vertices=verts, tissue_faces=faces,
                            ground_truth=np.arange(n) % 2 == 0, latest_step=6, pending_gate="retraction")
    assert view.step == 4 and view.newest_step == 6 and view.acquisition_index == 12
    assert view.retraction_plane == (0.0, 1.0, 0.025)  # (a, b) normalised, c with it
    assert np.array_equal(view.lifted_mask, query[:, 1] >= 0.025)
    assert np.allclose(view.layers[vs.POSTERIOR_STD], 0.2) and np.array_equal(view.layers[vs.POSTERIOR_MEAN], mu)
    assert view.layers[vs.CLASSIFIER_VOTES][5] == 0.75 and view.layers[vs.CLASSIFIER_VOTES][0] == 0.0
    assert view.layers[vs.OCCLUSION][7] == 1.0 and view.layers[vs.OCCLUSION].sum() == 1.0
    assert view.layers[vs.GROUND_TRUTH][:2].tolist() == [1.0, 0.0]
    assert np.all(np.isfinite(view.layers[vs.ACQUISITION]))
    assert np.array_equal(view.query_points[:, 2], np.zeros(n)) and list(view.incision_candidates) == [1, 2]
    with pytest.raises(ValueError, match="query_points"):
        view_from_record(record, query_points=query[:5], tissue_vertices=verts, tissue_faces=faces)


def test_console_animate_moves_tissue_and_arm_only() -> None:
    from bro_console.console.app import Console
    from bro_console.console.scene import SceneOptions

    v, f = box_mesh((0.01, 0.01, 0.05), subdivisions=0)
    link = vs.ArmLinkMesh("shaft", v, f, np.eye(4))
    app = Console(on_command=queue.Queue().put, port=0, print_url=False,
                  scene_options=SceneOptions(environment_map=None))
    try:
        view = dataclasses.replace(demo_view(1), arm_links=(link,))
        app.show(view)
        lifted = view.tissue_vertices + [0.0, 0.0, 0.01]
        pose = np.eye(4)
        pose[:3, 3] = [0.02, 0.0, 0.03]
        app.animate(lifted, arm_links=(dataclasses.replace(link, link_to_scene=pose),))
        assert np.allclose(app.scene.handles.tissue.vertices, lifted)
        assert np.allclose(app.scene.handles.arm_links["shaft"].position, [0.02, 0.0, 0.03])
        assert np.array_equal(app.view.tissue_vertices, lifted) and app.view.step == 1
        with pytest.raises(ValueError, match="tissue_vertices"):
            app.animate(lifted[:5])
    finally:
        app.stop()


def test_console_operator_panel_follows_the_view() -> None:
    """What the panels show for a view, and that syncing them to a view emits no command. They are built on
    the server-scoped GUI API (the same add_* calls as a client's), so no browser is needed here; the browser
    tests drive the real per-client panels."""
    import viser

    from bro_console.console.display_panel import DisplayCallbacks, DisplayPanel
    from bro_console.console.panels import OperatorPanel

    view = demo_view(2, latest_step=3)
    emitted: list = []
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        host = type("GuiHost", (), {"gui": server.gui, "client_id": 5})()  # what the panels use of a client
        display = DisplayPanel(host, callbacks=DisplayCallbacks(print, print, print, print, print), view=view,
                               layer=vs.POSTERIOR_MEAN)
        panel = OperatorPanel(host, emit=emitted.append, view=view, history={2: view.layers}, review=display.review,
                              min_dwell_s=0.0)
        assert not panel.approve.disabled and not panel.plane_angle.disabled
        assert display.step.value == 2 and display.step.max == 3 and not display.next.disabled
        assert "Retraction" in panel.proposal.content and emitted == []  # syncing the view emits nothing
        stored = dataclasses.replace(view, step=1, pending_gate=None, mode="autonomous", stored=True)
        panel.show(stored)
        display.show(stored, vs.POSTERIOR_STD, live=False)
        assert panel.approve.disabled and panel.skip.disabled and panel.plane_angle.disabled
        assert panel.mode.value == "autonomous" and display.layer.value == layer_style(vs.POSTERIOR_STD).label
        assert "stored step 1" in display.where.content and display.live.visible
        assert "Nothing waiting" in panel.proposal.content and emitted == []
        panel.inspect(17)
        x, y = view.query_points[17, :2] * 1000.0
        assert f"Point at ({x:.1f}, {y:.1f}) mm" in panel.inspector.content and "| 2 |" in panel.inspector.content
        assert "query point" not in panel.inspector.content and "#17" not in panel.inspector.content
    finally:
        server.stop()
