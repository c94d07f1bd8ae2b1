"""The console in a real browser: Debian's headless Chromium (SwiftShader WebGL) driven by Playwright."""

from __future__ import annotations

import dataclasses
import queue
from collections.abc import Iterator

import numpy as np
import pytest
from waits import distinct_colours, screenshot, taken_until, visible_text, wait_drawn, wait_until

from bro_console.console.app import Console, ShareTunnelDisabledError
from bro_console.console.demo_view import demo_view
from bro_console.console.layers import colorize, layer_style
from bro_console.console.scene import SceneOptions
from bro_console.console.view_state import POSTERIOR_MEAN, POSTERIOR_STD
from bro_console.console.wording import point_words
from bro_console.loop import commands as oc

pytest.importorskip("playwright")
VIEWPORT = {"width": 1600, "height": 1000}  # what the console is laid out for (README: the layout at 1600 x 1000)
LOAD_TIMEOUT_MS = 90_000  # a page load of viser under software WebGL on a busy 2-core machine


@pytest.fixture(scope="module")
def console() -> Iterator[tuple[Console, queue.Queue]]:
    commands: queue.Queue = queue.Queue()
    app = Console(on_command=commands.put, port=0, print_url=False, scene_options=SceneOptions(environment_map=None))
    try:
        app.show(demo_view(2, latest_step=3))
        yield app, commands
    finally:
        app.stop()


@pytest.fixture(scope="module")
def operator(browser, console) -> Iterator[tuple[object, int]]:
    """A tab opened with the printed operator URL (token in ?token=); yields (page, its client id)."""
    app, _ = console
    context = browser.new_context(viewport=VIEWPORT)  # fresh profile: empty localStorage
    try:
        page = context.new_page()
        page.goto(app.url)
        page.get_by_role("button", name="Approve").wait_for(timeout=LOAD_TIMEOUT_MS)
        (client_id,) = app.gate.operator_ids
        yield page, client_id
    finally:
        context.close()


@pytest.fixture()
def viewer_context(browser) -> Iterator[object]:
    context = browser.new_context(viewport=VIEWPORT)
    try:
        yield context
    finally:
        context.close()


def _drain(commands: queue.Queue) -> None:
    while not commands.empty():
        commands.get_nowait()


def _commands_until(commands: queue.Queue, kind: type, timeout_s: float = 60.0) -> list[oc.OperatorCommand]:
    """Every command received up to and including the next ``kind`` one."""
    return taken_until(commands, lambda c: isinstance(c, kind), f"a {kind.__name__} command", timeout_s)


def _next_command(commands: queue.Queue, kind: type, timeout_s: float = 60.0) -> oc.OperatorCommand:
    return _commands_until(commands, kind, timeout_s)[-1]


def _inputs(page):
    """Every visible input element of the page (text fields, selects, sliders, checkboxes)."""
    return page.locator("input:visible, textarea:visible, select:visible, [role=slider]:visible")


def _scene_region(image: np.ndarray) -> np.ndarray:
    """The part of the viewport left of the control panel and below the notification toast."""
    return image[160:, : int(image.shape[1] * 0.66)]


def _screen_point(app: Console, client_id: int, point: np.ndarray, page) -> tuple[float, float]:
    """Viewport pixel of a scene-frame point, from the client's camera (viser cameras are OpenCV-style)."""
    import viser.transforms as vtf

    cam = app.server.get_clients()[client_id].camera
    rot = vtf.SO3(np.asarray(cam.wxyz)).as_matrix()
    p_cam = rot.T @ (point - np.asarray(cam.position))
    box = page.locator("canvas").first.bounding_box()
    f = 0.5 * box["height"] / np.tan(cam.fov / 2)
    return (box["x"] + box["width"] / 2 + f * p_cam[0] / p_cam[2],
            box["y"] + box["height"] / 2 + f * p_cam[1] / p_cam[2])


def _wait_camera(app: Console, client_id: int, timeout_s: float = 60.0) -> None:
    """Wait until the client's camera reports the framed pose (looking at the grid centre)."""
    wait_until(lambda: np.allclose(app.server.get_clients()[client_id].camera.look_at,
                                   app.server.initial_camera.look_at, atol=1e-3),
               timeout_s, "the client's camera at the framed pose")


def _gold(region: np.ndarray) -> np.ndarray:
    """Pixels of the q* star's gold."""
    return (region[..., 0] > 200) & (region[..., 1] > 140) & (region[..., 2] < 90)


def test_console_renders_non_blank_scene(console, operator) -> None:
    app, _ = console
    page, client_id = operator
    render = wait_drawn(lambda: app.server.get_clients()[client_id].get_render(height=240, width=320, timeout=30.0),
                        lambda image: image.std() > 10.0, "a render of the scene that is not blank")
    assert render.shape == (240, 320, 3)
    region = wait_drawn(lambda: _scene_region(screenshot(page)),
                        lambda image: _gold(image).sum() > 20 and distinct_colours(image) > 200,
                        "the gold q* star in a drawn scene on the page")
    assert _gold(region).sum() > 20 and distinct_colours(region) > 200
    # The test browser's script found viser's once-a-second idle redraw and its pixel-ratio setting
    # (conftest.py's LIGHTER_SOFTWARE_RENDERING): the scene above was drawn all the same.
    assert page.evaluate("window.__broIdleRedrawsStretched") >= 1 and page.evaluate("window.__broPixelRatioAsked") >= 1


def test_console_operator_approves_and_steps(console, operator) -> None:
    app, commands = console
    page, client_id = operator
    assert "token=" not in page.url  # the login redirect took it out of the address bar
    _drain(commands)
    page.get_by_role("button", name="Approve").click()
    approve = _next_command(commands, oc.Approve)
    assert (approve.client_id, approve.step, approve.gate) == (client_id, 2, "retraction")
    assert approve.proposal_id == app.view.proposal_id  # the proposal the operator saw
    page.get_by_role("button", name="EMERGENCY STOP").click()
    # The press takes both of its paths (viser's, with the tab, and the E-STOP endpoint's, with the session):
    # the one that arrives first is the command; presses waiting together are one stop.
    stop = _next_command(commands, oc.EmergencyStop)
    (label,) = app.sessions.labels
    assert stop.client_id in (client_id, -1) and stop.session == label
    page.get_by_role("button", name="Previous step").click()
    assert _next_command(commands, oc.ShowStep).target_step == 1
    page.get_by_role("combobox", name="Mode", exact=True).click()
    page.get_by_role("option", name="autonomous").click()
    visible_text(page, "Switch to autonomous?")  # nothing is sent before confirming
    assert not any(isinstance(c, oc.SetMode) for c in list(commands.queue))
    page.get_by_role("button", name="Switch to autonomous").click()
    assert _next_command(commands, oc.SetMode).mode == "autonomous"


def test_console_click_on_surface_picks_query_point(console, operator) -> None:
    app, commands = console
    page, client_id = operator
    _drain(commands)
    _wait_camera(app, client_id)
    view = app.view
    target = int(np.argmin(np.hypot(view.query_points[:, 0] + 0.03, view.query_points[:, 1] - 0.0)))
    on_top = view.query_points[target] + [0.0, 0.0, 0.012]  # the box's top face above the query point
    x, y = _screen_point(app, client_id, on_top, page)
    page.mouse.click(x, y)  # the default mode inspects: the inspector shows the point, nothing is sent
    visible_text(page, point_words(view.query_points[target]))
    page.get_by_role("combobox", name="Clicking the tissue").click()
    page.get_by_role("option", name="moves q* (retraction)").click()
    wait_until(lambda: app.operator_panel(client_id).click_mode.value == "moves q* (retraction)",
               what="the edit mode on the server")
    page.mouse.click(x, y)  # in the edit mode the same click proposes the point as q*
    picks = [c for c in _commands_until(commands, oc.PickQueryPoint) if isinstance(c, oc.PickQueryPoint)]
    (pick,) = picks  # the inspecting click, made first, sent none
    assert (pick.client_id, pick.gate, pick.edit, pick.proposal_id) == (client_id, "retraction", True, view.proposal_id)
    picked = view.query_points[pick.index]
    assert np.hypot(*(picked - view.query_points[target])[:2]) <= 0.0051  # the point or a grid neighbour
    visible_text(page, point_words(view.query_points[pick.index]))
    page.get_by_role("combobox", name="Clicking the tissue").click()
    page.get_by_role("option", name="inspects a point").click()


def test_console_plane_override_and_refusal_reason(console, operator) -> None:
    app, commands = console
    page, client_id = operator
    _drain(commands)
    a, b, c = app.view.retraction_plane
    turned = round(float(np.degrees(np.arctan2(b, a))) + 1.0, 1)
    page.get_by_label("Plane angle (deg)").fill(f"{turned}")
    page.get_by_role("button", name="Apply plane").click()
    adjust = _next_command(commands, oc.AdjustPlane)
    assert adjust.client_id == client_id and adjust.proposal_id == app.view.proposal_id
    assert np.degrees(adjust.angle_rad) == pytest.approx(turned, abs=1e-9)  # exactly the typed angle
    assert np.isclose(adjust.offset_m, round(c * 1000.0, 1) / 1000.0)
    app.refuse(adjust, "q* would not be lifted by this plane")
    notice = visible_text(page, "q* would not be lifted by this plane")
    shown = app.view
    app.show(dataclasses.replace(shown, status="redrawn with the notice up"))  # a redraw keeps the notice
    visible_text(page, "redrawn with the notice up")
    assert notice.is_visible()  # it stays until dismissed
    app.show(shown)
    page.get_by_role("button", name="Dismiss").click()
    notice.wait_for(state="hidden", timeout=LOAD_TIMEOUT_MS)


def test_console_layer_selector_recolours_heat_map(console, operator) -> None:
    app, _ = console
    page, _ = operator
    view = app.view
    before = _scene_region(screenshot(page))
    page.get_by_role("combobox", name="Heat-map layer").click()
    page.get_by_role("option", name=layer_style(POSTERIOR_STD).label).click()
    wait_until(lambda: app.scene.layer == POSTERIOR_STD, 60.0, "the server's layer to change")
    expected = colorize(layer_style(POSTERIOR_STD), view.layers[POSTERIOR_STD])
    assert np.array_equal(app.scene.heat_map_colors, expected)
    # Software WebGL on a loaded machine can take a while to redraw.
    wait_drawn(lambda: _scene_region(screenshot(page)),
               lambda image: (np.abs(image - before).max(axis=-1) > 40).mean() > 0.02,
               "the heat map in the browser to change colour")
    app.set_layer(POSTERIOR_MEAN)


def test_console_viewer_without_token_has_no_controls(console, operator, viewer_context) -> None:
    app, commands = console
    _, operator_id = operator
    _drain(commands)
    page = viewer_context.new_page()
    page.goto(f"http://127.0.0.1:{app.port}/")
    page.get_by_role("link", name="Log in as operator").wait_for(timeout=LOAD_TIMEOUT_MS)
    # A viewer may only look: step through stored steps (its own view) and move its own camera.
    for label in ("Previous step", "Next step", "Operator view", "Top view"):
        page.get_by_role("button", name=label).wait_for(timeout=LOAD_TIMEOUT_MS)
        assert page.get_by_role("button", name=label).count() == 1, label
    visible_text(page, "Step 2")  # the viewer's panel is built: what is missing now is never sent
    for label in ("Approve", "Skip", "EMERGENCY STOP", "Pause", "Resume", "Stop session", "Share", "Log out"):
        assert page.get_by_role("button", name=label).count() == 0, label
    for label in ("Mode", "Acquisition", "Heat-map layer", "Plane angle (deg)", "Observed cloud", "Tissue"):
        assert page.get_by_text(label, exact=True).count() == 0, label
    # No input but the step slider (its number box and its track): the token is typed on the console's own
    # login page, never into viser's GUI.
    assert _inputs(page).count() == page.locator("[role=slider]:visible").count() * 2
    (viewer_id,) = set(app.server.get_clients()) - {operator_id}
    assert not app.gate.is_operator(viewer_id)
    # A click on the tissue changes nothing (wrong tokens: tests/console/test_console_access_browser.py).
    _wait_camera(app, viewer_id)
    x, y = _screen_point(app, viewer_id, app.view.query_points[400] + [0, 0, 0.012], page)
    page.mouse.click(x, y)
    page.get_by_role("button", name="Previous step").click()  # then a control of its own, sent after the click
    received = _commands_until(commands, oc.ShowStep)
    assert [type(c) for c in received] == [oc.ShowStep] and received[0].client_id == viewer_id  # the click sent none
    assert not app.gate.is_operator(viewer_id)


def test_console_typed_token_unlocks_and_survives_reload(console, viewer_context) -> None:
    app, _ = console
    page = viewer_context.new_page()
    page.goto(f"http://127.0.0.1:{app.port}/")
    page.get_by_role("link", name="Log in as operator").click()
    page.get_by_label("Operator token").fill(app.token)
    page.get_by_role("button", name="Log in").click()
    page.get_by_role("button", name="Approve").wait_for(timeout=LOAD_TIMEOUT_MS)
    page.reload()
    page.get_by_role("button", name="Approve").wait_for(timeout=LOAD_TIMEOUT_MS)


def test_console_share_tunnel_is_disabled(console) -> None:
    app, _ = console
    with pytest.raises(ShareTunnelDisabledError):
        app.server.request_share_url()
    assert app.server.get_host() == "127.0.0.1"


def _magenta(image: np.ndarray) -> np.ndarray:
    """Pixels of the candidates' colour (255, 0, 255), allowing for shading and antialiasing."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return (r > 200) & (b > 200) & (g < 90)


def test_incision_candidates_are_visible_with_the_default_settings(console, operator, browser) -> None:
    """At an incision gate, with nothing toggled, the candidates' colour is on screen where they project
    (a 1600 x 1000 tab, as in docs/console), and nothing else in the view has that colour."""
    app, _ = console
    context = browser.new_context(viewport={"width": 1600, "height": 1000})
    page = context.new_page()
    before = set(app.server.get_clients())
    page.goto(f"http://127.0.0.1:{app.port}/")
    visible_text(page, "Step 2")
    (client_id,) = set(app.server.get_clients()) - before
    view = demo_view(2, latest_step=3)
    candidates = np.flatnonzero(view.layers[POSTERIOR_MEAN] > 0.6)[:25]
    gate = dataclasses.replace(view, pending_gate="incision", incision_candidates=candidates,
                               retraction_plane=None, lifted_mask=None, acquisition_index=None)
    try:
        app.show(dataclasses.replace(gate, incision_candidates=np.zeros(0, np.int64), status="no candidates"))
        _wait_camera(app, client_id)
        visible_text(page, "no candidates")
        image = wait_drawn(lambda: screenshot(page), lambda image: distinct_colours(_scene_region(image)) > 200,
                           "the incision gate drawn without candidates")
        left = int(page.locator("canvas").first.bounding_box()["x"])  # the legend's magenta glyph is left of it
        assert _magenta(image[:, left:]).sum() == 0  # no candidates: the colour is nowhere in the view

        def hits(image: np.ndarray) -> int:
            found = 0
            for j in candidates:
                x, y = _screen_point(app, client_id, view.query_points[j] + [0, 0, 0.002], page)
                patch = image[max(0, int(y) - 4):int(y) + 5, max(0, int(x) - 4):int(x) + 5]
                found += bool(_magenta(patch).any())
            return found

        app.show(gate)
        wait_drawn(lambda: screenshot(page), lambda image: hits(image) >= 0.8 * len(candidates),
                   f"at least 80 % of the {len(candidates)} candidates visible")
    finally:
        app.show(view)
        context.close()


def test_camera_presets_move_only_the_clicking_tab(console, operator, viewer_context) -> None:
    app, _ = console
    page, client_id = operator
    viewer = viewer_context.new_page()
    before = set(app.server.get_clients())
    viewer.goto(f"http://127.0.0.1:{app.port}/")
    viewer.get_by_role("button", name="Top view").wait_for(timeout=LOAD_TIMEOUT_MS)
    (viewer_id,) = set(app.server.get_clients()) - before
    _wait_camera(app, viewer_id)
    eye, target = app.scene.framing("top")
    page.get_by_role("button", name="Top view").click()
    wait_until(lambda: np.allclose(app.server.get_clients()[client_id].camera.position, eye, atol=1e-3), 60.0,
               "the operator's camera at the top view")
    assert np.allclose(app.server.get_clients()[client_id].camera.look_at, target, atol=1e-3)
    assert not np.allclose(app.server.get_clients()[viewer_id].camera.position, eye, atol=1e-3)  # untouched
    page.get_by_role("button", name="Operator view").click()
    operator_eye, _ = app.scene.framing("operator")
    wait_until(lambda: np.allclose(app.server.get_clients()[client_id].camera.position, operator_eye, atol=1e-3),
               60.0, "Operator view (reset) to bring the camera back")
