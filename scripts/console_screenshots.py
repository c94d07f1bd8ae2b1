"""Screenshots of the console at a retraction gate and an incision gate, per primitive, for docs/console/.

    python scripts/console_screenshots.py --out docs/console [--scenes box cylinder ellipsoid] [--seed 3]

Runs the console on the simulator with the shipped ensemble, opens it in headless Chromium at 1600 x 1000
as an operator, and saves ``<scene>_retraction.png`` (the first proposal) and ``<scene>_incision.png``
(after approving it: the map updated with the step's observation, the candidates in magenta).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.scene import SceneOptions
from bro_console.loop.runner import LoopRunner
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]


def _wait(predicate, what: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.05)


def shoot(scene: str, seed: int, out: Path, browser) -> list[Path]:
    settings = LoopSettings(mode="supervised", max_steps=3, seed=seed, confirm_empty_incisions=True)
    loop = simulated_loop(scene, seed, settings)
    holder: dict = {}
    console = Console(on_command=lambda c: holder["c"].on_command(c), port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None))
    controller = holder["c"] = ConsoleController(LoopRunner(loop), console)
    controller.start()
    saved = []
    try:
        page = browser.new_context(viewport={"width": 1600, "height": 1000}).new_page()
        page.goto(console.url)
        approve = page.get_by_role("button", name="Approve")
        approve.wait_for(timeout=60_000)
        try:  # viser's "software WebGL" notice (headless Chromium has no GPU): cosmetic, close it
            page.locator(".mantine-Notification-closeButton").first.click(timeout=10_000)
        except PlaywrightTimeoutError:
            pass
        _wait(lambda: loop.pending()[0] == "retraction", "the retraction gate")
        time.sleep(2.5)  # let the browser render the scene
        saved.append(out / f"{scene}_retraction.png")
        page.screenshot(path=str(saved[-1]))
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", "the incision gate")
        time.sleep(2.5)
        saved.append(out / f"{scene}_incision.png")
        page.screenshot(path=str(saved[-1]))
    finally:
        controller.close()
        console.stop()
        loop.events.close()
    return saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/console"))
    parser.add_argument("--scenes", nargs="+", default=["box", "cylinder", "ellipsoid"])
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
        try:
            for scene in args.scenes:
                for path in shoot(scene, args.seed, args.out, browser):
                    print(path)
        finally:
            browser.close()


if __name__ == "__main__":
    main()
