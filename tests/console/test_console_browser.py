"""The console in a real browser: Debian's headless Chromium (SwiftShader WebGL) driven by Playwright."""

from __future__ import annotations

import dataclasses
import io
import queue
import time
from collections.abc import Iterator

import numpy as np
import pytest

from bro_console.console import operator_commands as oc
from bro_console.console.app import Console, ShareTunnelDisabledError
from bro_console.console.demo_view import demo_view
from bro_console.console.layers import colorize, layer_style
from bro_console.console.scene import SceneOptions
from bro_console.console.view_state import POSTERIOR_MEAN, POSTERIOR_STD

pytest.importorskip("playwright")
CHROMIUM = "/usr/bin/chromium"  # Debian's; never `playwright install`
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1100, "height": 720}
LOAD_TIMEOUT_MS = 45_000


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield chromium
        finally:
            chromium.close()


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


def _next_command(commands: queue.Queue, kind: type, timeout_s: float = 20.0) -> oc.OperatorCommand:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            cmd = commands.get(timeout=max(0.05, deadline - time.monotonic()))
        except queue.Empty:
            break
        if isinstance(cmd, kind):
            return cmd
    raise AssertionError(f"no {kind.__name__} command within {timeout_s} s")


def _inputs(page):
    """Every visible input element of the page (text fields, selects, sliders, checkboxes)."""
    return page.locator("input:visible, textarea:visible, select:visible, [role=slider]:visible")


def _screenshot(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(np.int16)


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


def _wait_camera(app: Console, client_id: int, timeout_s: float = 20.0) -> None:
    """Wait until the client's camera reports the framed pose (looking at the grid centre)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        cam = app.server.get_clients()[client_id].camera
        if np.allclose(cam.look_at, app.server.initial_camera.look_at, atol=1e-3):
            return
        time.sleep(0.1)
    raise AssertionError("the client's camera never reached the framed pose")


def test_console_renders_non_blank_scene(console, operator) -> None:
    app, _ = console
    page, client_id = operator
    render = app.server.get_clients()[client_id].get_render(height=240, width=320, timeout=30.0)
    assert render.shape == (240, 320, 3)
    assert render.std() > 10.0
    region = _scene_region(_screenshot(page))
    gold = (region[..., 0] > 200) & (region[..., 1] > 140) & (region[..., 2] < 90)
    assert gold.sum() > 20, "the gold q* star is not on screen"
    assert len(np.unique(region.reshape(-1, 3), axis=0)) > 200, "the scene looks blank"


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
    assert _next_command(commands, oc.EmergencyStop).client_id == client_id
    page.get_by_role("button", name="Previous step").click()
    assert _next_command(commands, oc.ShowStep).target_step == 1
    page.get_by_role("combobox", name="Mode", exact=True).click()
    page.get_by_role("option", name="autonomous").click()
    page.get_by_text("Switch to autonomous?").first.wait_for(timeout=20_000)  # nothing is sent before confirming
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
    page.get_by_text("(query point #").first.wait_for(timeout=20_000)
    time.sleep(1.0)
    assert not any(isinstance(c, oc.PickQueryPoint) for c in list(commands.queue))
    page.get_by_role("combobox", name="Clicking the tissue").click()
    page.get_by_role("option", name="moves q* (retraction)").click()
    time.sleep(1.0)
    page.mouse.click(x, y)  # in the edit mode the same click proposes the point as q*
    pick = _next_command(commands, oc.PickQueryPoint)
    assert (pick.client_id, pick.gate, pick.edit, pick.proposal_id) == (client_id, "retraction", True, view.proposal_id)
    picked = view.query_points[pick.index]
    assert np.hypot(*(picked - view.query_points[target])[:2]) <= 0.0051  # the point or a grid neighbour
    page.get_by_text(f"query point #{pick.index}").wait_for(timeout=20_000)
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
    page.get_by_text("q* would not be lifted by this plane").wait_for(timeout=20_000)
    app.show(app.view)  # a redraw keeps the notice: it stays until dismissed
    time.sleep(1.0)
    assert page.get_by_text("q* would not be lifted by this plane").first.is_visible()
    page.get_by_role("button", name="Dismiss").click()
    page.get_by_text("q* would not be lifted by this plane").wait_for(state="hidden", timeout=20_000)


def test_console_layer_selector_recolours_heat_map(console, operator) -> None:
    app, _ = console
    page, _ = operator
    view = app.view
    before = _scene_region(_screenshot(page))
    page.get_by_role("combobox", name="Heat-map layer").click()
    page.get_by_role("option", name=layer_style(POSTERIOR_STD).label).click()
    deadline = time.monotonic() + 10.0
    while app.scene.layer != POSTERIOR_STD and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.scene.layer == POSTERIOR_STD
    expected = colorize(layer_style(POSTERIOR_STD), view.layers[POSTERIOR_STD])
    assert np.array_equal(app.scene.heat_map_colors, expected)
    deadline = time.monotonic() + 20.0  # software WebGL on a loaded machine can take a while to redraw
    while True:
        changed = np.abs(_scene_region(_screenshot(page)) - before).max(axis=-1) > 40
        if changed.mean() > 0.02 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert changed.mean() > 0.02, "the heat map in the browser did not change colour"
    app.set_layer(POSTERIOR_MEAN)


def test_console_viewer_without_token_has_no_controls(console, operator, viewer_context) -> None:
    app, commands = console
    _, operator_id = operator
    _drain(commands)
    page = viewer_context.new_page()
    page.goto(f"http://127.0.0.1:{app.port}/")
    page.get_by_text("Step 2").wait_for(timeout=LOAD_TIMEOUT_MS)
    page.get_by_role("link", name="Log in as operator").wait_for(timeout=LOAD_TIMEOUT_MS)
    time.sleep(1.0)
    for label in ("Approve", "Skip", "EMERGENCY STOP", "Pause", "Resume", "Stop session", "Share", "Log out"):
        assert page.get_by_role("button", name=label).count() == 0, label
    for label in ("Mode", "Acquisition", "Heat-map layer", "Plane angle (deg)", "Observed cloud", "Tissue"):
        assert page.get_by_text(label, exact=True).count() == 0, label
    # A viewer may only look: step through stored steps (its own view) and move its own camera.
    for label in ("Previous step", "Next step", "Operator view", "Top view"):
        assert page.get_by_role("button", name=label).count() == 1, label
    # No input but the step slider (its number box and its track): the token is typed on the console's own
    # login page, never into viser's GUI.
    assert _inputs(page).count() == page.locator("[role=slider]:visible").count() * 2
    (viewer_id,) = set(app.server.get_clients()) - {operator_id}
    assert not app.gate.is_operator(viewer_id)
    # A click on the tissue changes nothing (wrong tokens: tests/console/test_console_access_browser.py).
    _wait_camera(app, viewer_id)
    x, y = _screen_point(app, viewer_id, app.view.query_points[400] + [0, 0, 0.012], page)
    page.mouse.click(x, y)
    time.sleep(1.5)
    assert commands.empty()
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
    page.get_by_text("Step 2").first.wait_for(timeout=LOAD_TIMEOUT_MS)
    (client_id,) = set(app.server.get_clients()) - before
    view = demo_view(2, latest_step=3)
    candidates = np.flatnonzero(view.layers[POSTERIOR_MEAN] > 0.6)[:25]
    gate = dataclasses.replace(view, pending_gate="incision", incision_candidates=candidates,
                               retraction_plane=None, lifted_mask=None, acquisition_index=None)
    try:
        app.show(dataclasses.replace(gate, incision_candidates=np.zeros(0, np.int64)))
        _wait_camera(app, client_id)
        time.sleep(1.0)
        assert _magenta(_screenshot(page)).sum() == 0  # no candidates: the colour is nowhere
        app.show(gate)
        deadline = time.monotonic() + 20.0
        while True:
            image = _screenshot(page)
            hits = 0
            for j in candidates:
                x, y = _screen_point(app, client_id, view.query_points[j] + [0, 0, 0.002], page)
                patch = image[max(0, int(y) - 4):int(y) + 5, max(0, int(x) - 4):int(x) + 5]
                hits += bool(_magenta(patch).any())
            if hits >= 0.8 * len(candidates) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert hits >= 0.8 * len(candidates), f"only {hits} of {len(candidates)} candidates visible"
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
    deadline = time.monotonic() + 20.0
    while not np.allclose(app.server.get_clients()[client_id].camera.position, eye, atol=1e-3):
        assert time.monotonic() < deadline, "the operator's camera did not move to the top view"
        time.sleep(0.1)
    assert np.allclose(app.server.get_clients()[client_id].camera.look_at, target, atol=1e-3)
    assert not np.allclose(app.server.get_clients()[viewer_id].camera.position, eye, atol=1e-3)  # untouched
    page.get_by_role("button", name="Operator view").click()
    operator_eye, _ = app.scene.framing("operator")
    deadline = time.monotonic() + 20.0
    while not np.allclose(app.server.get_clients()[client_id].camera.position, operator_eye, atol=1e-3):
        assert time.monotonic() < deadline, "Operator view (reset) did not bring the camera back"
        time.sleep(0.1)
