"""Console cost of one loop step: server-side time to push a full ConsoleView, with and without a browser.

Times, side by side in one run on the demo step (30 x 30 grid, a subdivided box surface, a cloud of the
given size): ``Console.show`` (tissue mesh, cloud, heat-map image, plane, star, candidates, panels) with no
browser connected and with one operator tab in headless Chromium (SwiftShader); the full update the
controller makes per event: the view plus the camera panel (a 320 x 240 RGB-D frame cropped, q* and the
candidates projected) and the arm panel (target: <= 100 ms server-side); ``Console.animate`` (one
solver frame); a heat-map layer switch; and
the latency from a Playwright click on Approve to the command reaching the ``on_command`` callback.

    python benchmarks/bench_console.py [--repeats 20] [--cloud 20000] [--subdivisions 5] [--screenshots docs]

``--screenshots DIR`` also saves DIR/console_foundation.png (operator tab) and DIR/console_foundation_viewer.png
(a tab without the token, posterior-std layer, metrics expanded) of the default demo step, 1280 x 800.
"""

from __future__ import annotations

import argparse
import dataclasses
import queue
import time
from pathlib import Path

import numpy as np

from bro_console.console.app import Console
from bro_console.console.demo_view import demo_view
from bro_console.console.scene import SceneOptions
from bro_console.console.view_state import POSTERIOR_MEAN, POSTERIOR_STD
from bro_console.loop import commands as oc

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def time_show(app: Console, views: list, repeats: int) -> np.ndarray:
    """Seconds per ``app.show`` call, alternating between the given views so every call changes everything."""
    out = []
    for i in range(repeats):
        t0 = time.perf_counter()
        app.show(views[i % len(views)])
        app.server.flush()
        out.append(time.perf_counter() - t0)
    return np.array(out)


def time_animate(app: Console, repeats: int) -> np.ndarray:
    """Seconds per ``app.animate`` call (one solver frame: the tissue surface moves, nothing else)."""
    base = app.view.tissue_vertices
    out = []
    for i in range(repeats):
        frame = base + [0.0, 0.0, 0.0005 * (i % 5)]
        t0 = time.perf_counter()
        app.animate(frame)
        app.server.flush()
        out.append(time.perf_counter() - t0)
    return np.array(out)


def _panel_inputs(view):
    """A synthetic camera frame looking down at the demo grid, and an arm readout of the DH model."""
    from bro_console.camera.frames import CameraIntrinsics, RGBDFrame, look_at
    from bro_console.robot.dh_kinematics import DhKinematics
    from bro_console.robot.status import ArmReadout

    k = CameraIntrinsics.from_fov(320, 240, 58.0)
    centre = view.query_points.mean(axis=0)
    pose = look_at(centre + [0.0, -0.12, 0.2], centre)
    rng = np.random.default_rng(0)
    frame = RGBDFrame(rng.uniform(0.15, 0.3, (240, 320)).astype(np.float32),
                      rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), k, pose)
    kin = DhKinematics()
    q = np.zeros(6)
    q[2] = 0.12
    readout = ArmReadout(tuple(kin.limits.names), q, kin.limits.lower, kin.limits.upper, kin.forward(q), -0.3,
                         "ENABLED")
    return frame, readout


def time_full_update(app: Console, views: list, repeats: int) -> np.ndarray:
    """Seconds per full controller update: the view, the camera panel image and the arm panel."""
    from bro_console.console.camera_image import camera_panel_images, plan_overlay

    frame, readout = _panel_inputs(views[0])
    out = []
    for i in range(repeats):
        view = views[i % len(views)]
        t0 = time.perf_counter()
        app.show(view)
        rgb, depth = camera_panel_images(frame, region=view.query_points, plan=plan_overlay(view))
        app.camera.show(rgb, depth, f"frame {i}")
        app.arm.show(readout)
        app.server.flush()
        out.append(time.perf_counter() - t0)
    return np.array(out)


def time_layer_switch(app: Console, repeats: int) -> np.ndarray:
    out = []
    for i in range(repeats):
        t0 = time.perf_counter()
        app.set_layer(POSTERIOR_STD if i % 2 == 0 else POSTERIOR_MEAN)
        out.append(time.perf_counter() - t0)
    return np.array(out)


def save_screenshots(browser, folder: Path) -> None:
    """The docs screenshots: an operator tab and a viewer tab on a fresh console with steps 0-3 shown."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

    folder.mkdir(parents=True, exist_ok=True)
    app = Console(on_command=queue.Queue().put, port=0, print_url=False, scene_options=SceneOptions(environment_map=None))
    try:
        for step in (0, 1, 2, 3, 2):
            app.show(demo_view(step, latest_step=3))
        for name, url in (("console_foundation", app.url), ("console_foundation_viewer", f"http://127.0.0.1:{app.port}/")):
            context = browser.new_context(viewport={"width": 1280, "height": 800})
            page = context.new_page()
            page.goto(url)
            (page.get_by_role("button", name="Approve") if url == app.url
             else page.get_by_role("link", name="Log in as operator")).wait_for(timeout=60_000)
            try:  # the "software WebGL" toast; cosmetic, so a slow page may keep it
                page.locator(".mantine-Notification-closeButton").first.click(timeout=10_000)
            except PlaywrightTimeoutError:
                pass
            if url != app.url:
                app.set_layer(POSTERIOR_STD)
                page.get_by_text("Metrics over steps").click()
            time.sleep(3.0)
            page.screenshot(path=str(folder / f"{name}.png"))
            context.close()
    finally:
        app.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--cloud", type=int, default=20000, help="observed-cloud points per step")
    parser.add_argument("--subdivisions", type=int, default=5, help="box surface: 12 * 4**k triangles")
    parser.add_argument("--screenshots", type=Path, default=None, help="folder to save the docs screenshots in")
    args = parser.parse_args()

    views = [demo_view(s, latest_step=3, subdivisions=args.subdivisions, cloud_points=args.cloud) for s in (2, 3)]
    print(f"step: {len(views[0].tissue_faces)} tissue triangles, {len(views[0].cloud_points)} cloud points, "
          f"{views[0].n_query_points} query points, {len(views[0].layers)} layers")
    commands: queue.Queue = queue.Queue()
    app = Console(on_command=commands.put, port=0, print_url=False, scene_options=SceneOptions(environment_map=None))
    try:
        first = time_show(app, views[:1], 1)[0]
        alone = time_show(app, views, args.repeats)
        full_alone = time_full_update(app, views, args.repeats)
        switch_alone = time_layer_switch(app, args.repeats)
        animate_alone = time_animate(app, args.repeats)

        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_context(viewport={"width": 1100, "height": 720}).new_page()
                page.goto(app.url)
                approve = page.get_by_role("button", name="Approve")
                approve.wait_for(timeout=60_000)
                connected = time_show(app, views, args.repeats)
                full_connected = time_full_update(app, views, args.repeats)
                switch_connected = time_layer_switch(app, args.repeats)
                animate_connected = time_animate(app, args.repeats)
                latencies = []
                for i in range(5):
                    app.show(dataclasses.replace(views[0], proposal_id=(100 + i, 0)))  # a fresh proposal: enabled
                    page.wait_for_function("() => [...document.querySelectorAll('button')].some("
                                           "b => b.textContent.includes('Approve') && !b.disabled)", timeout=20_000)
                    while not commands.empty():
                        commands.get_nowait()
                    t0 = time.perf_counter()
                    approve.click()
                    while not isinstance(commands.get(timeout=10), oc.Approve):
                        pass
                    latencies.append(time.perf_counter() - t0)
                if args.screenshots is not None:
                    save_screenshots(browser, args.screenshots)
            finally:
                browser.close()
    finally:
        app.stop()

    def row(name: str, seconds: np.ndarray) -> None:
        print(f"{name:<44s} median {1e3 * np.median(seconds):7.1f} ms   max {1e3 * seconds.max():7.1f} ms")

    print(f"{'first show (creates every scene node)':<44s} {1e3 * first:7.1f} ms")
    row("show, no browser", alone)
    row("show, one operator tab connected", connected)
    row("full update (view + camera + arm), no browser", full_alone)
    row("full update (view + camera + arm), one tab", full_connected)
    row("layer switch, no browser", switch_alone)
    row("layer switch, one tab connected", switch_connected)
    row("animate (tissue frame), no browser", animate_alone)
    row("animate (tissue frame), one tab connected", animate_connected)
    row("Approve click -> on_command (Playwright)", np.array(latencies))
    print(f"ratio show connected / alone: {np.median(connected) / np.median(alone):.2f}")


if __name__ == "__main__":
    main()
