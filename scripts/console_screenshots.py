"""Screenshots of the console in every state a surgeon meets, per primitive, for docs/console/.

    python scripts/console_screenshots.py --out docs/console [--scenes box cylinder ellipsoid] [--seed 3]

Runs the console on the simulator with the shipped ensemble (supervised, two steps), opens it in headless
Chromium at 1600 x 1000 as an operator and saves, per scene, ``<scene>_<state>.png`` for the states:

- ``retraction``: the first proposal;
- ``paused``: the same gate, paused;
- ``stopped``: after the EMERGENCY STOP (pressed with its key, Esc), then reset and resumed;
- ``incision``: after approving the retraction (the map updated with the step's observation, the candidates
  in magenta);
- ``stepped_back``: after approving the incision, the tab looking at the stored step 0 while step 1's
  retraction waits (or, when step 0 cut every disc, after the end);
- ``finished``: the run summary (the operator stops the session at step 1, or every disc was cut).

Each PNG is quantised to 256 colours (the console's flat colours lose nothing visible) to keep docs/ small.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

from playwright.sync_api import Page
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.scene import SceneOptions
from bro_console.loop.runner import LoopRunner
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]
RENDER_S = 2.5
"""How long the browser is given to render a state before its screenshot (software WebGL is slow)."""


def _wait(predicate: Callable[[], object], what: str, timeout_s: float = 300.0,
          report: Callable[[], str] | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}" + ("" if report is None else f" ({report()})"))
        time.sleep(0.05)


def _save(page: Page, path: Path) -> Path:
    """Screenshot ``page`` into ``path`` as a 256-colour PNG."""
    import io

    from PIL import Image

    time.sleep(RENDER_S)
    for close in page.locator(".mantine-Notification-closeButton").all():  # viser's "software WebGL" notice
        try:
            close.click(timeout=2_000)
        except PlaywrightTimeoutError:
            pass
    try:
        page.locator(".mantine-Notification-root").first.wait_for(state="hidden", timeout=5_000)
    except PlaywrightTimeoutError:
        pass
    print(f"{time.strftime('%H:%M:%S')} {path.name}", flush=True)
    image = Image.open(io.BytesIO(page.screenshot())).convert("RGB")
    image.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(path, optimize=True)
    return path


def _click(page: Page, name: str) -> None:
    """Click the button ``name`` once it is enabled."""
    button = page.get_by_role("button", name=name).first
    _wait(button.is_enabled, f"the {name} button enabled")
    button.click()


def shoot(scene: str, seed: int, out: Path, browser) -> list[Path]:
    # Fewer Monte-Carlo draws and candidate planes than a run's defaults: the same pictures, in minutes.
    settings = LoopSettings(mode="supervised", max_steps=3, seed=seed, confirm_empty_incisions=True,
                            mc_samples=200, plane_samples=500)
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
        page.get_by_role("button", name="Approve").wait_for(timeout=180_000)
        try:  # viser's "software WebGL" notice (headless Chromium has no GPU): cosmetic, close it
            page.locator(".mantine-Notification-closeButton").first.click(timeout=10_000)
        except PlaywrightTimeoutError:
            pass

        def at(gate: str, step: int) -> Callable[[], bool]:
            return lambda: loop.pending()[0] == gate and loop.step_index == step

        def state() -> str:
            return f"loop: step {loop.step_index}, {loop.state}, gate {loop.pending()[0]}"

        _wait(at("retraction", 0), "the retraction gate", report=state)
        saved.append(_save(page, out / f"{scene}_retraction.png"))
        _click(page, "Pause")
        _wait(lambda: loop.snapshot().paused, "the pause", report=state)
        saved.append(_save(page, out / f"{scene}_paused.png"))
        _click(page, "Resume")
        _wait(lambda: not loop.snapshot().paused, "the resume", report=state)
        page.evaluate("document.activeElement && document.activeElement.blur()")
        page.keyboard.press("Escape")  # the E-STOP's key
        _wait(lambda: loop.emergency_stopped, "the emergency stop", report=state)
        saved.append(_save(page, out / f"{scene}_stopped.png"))
        _click(page, "Reset stop")
        _wait(lambda: not loop.emergency_stopped, "the reset", report=state)
        _click(page, "Resume")
        _wait(at("retraction", 0), "the retraction gate again", report=state)
        _click(page, "Approve")
        _wait(at("incision", 0), "the incision gate", report=state)
        saved.append(_save(page, out / f"{scene}_incision.png"))
        _click(page, "Approve")
        # Step 1's retraction, or the end of the run when step 0 cut every disc.
        _wait(lambda: at("retraction", 1)() or loop.snapshot().finished, "step 1 or the end", report=state)
        tab = min(console.gate.operator_ids)
        _click(page, "Previous step")
        _wait(lambda: console.showing_stored(tab) == 0, "the tab on stored step 0", report=state)
        saved.append(_save(page, out / f"{scene}_stepped_back.png"))
        _click(page, "Back to live")
        _wait(lambda: console.showing_stored(tab) is None, "the tab back to live", report=state)
        if not loop.snapshot().finished:
            _click(page, "Stop session")
        _wait(lambda: loop.snapshot().finished, "the end of the run", report=state)
        page.get_by_text("Run finished").first.wait_for(timeout=60_000)
        saved.append(_save(page, out / f"{scene}_finished.png"))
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
                    print(path, flush=True)
        finally:
            browser.close()


if __name__ == "__main__":
    main()
