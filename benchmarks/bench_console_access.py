"""E-STOP latency through the console's access layer, with and without a tokenless flood, in one run.

Each trial starts a simulated dissection loop (the tiny box scene of the tests, an untrained ensemble) behind
a console, opens the operator URL in headless Chromium, waits for the retraction gate and clicks EMERGENCY
STOP; the latency is from the browser's pointerdown on the button to ``loop.emergency_stopped`` (and, for
reference, from Playwright's ``click`` call, which first waits for the button to be stable). With the
flood (a process of its own, as an attacker's would be), 40 tokenless websocket clients (the console's own
Origin: the most a web page can do) connect, idle and reconnect every 10 s, and 500 empty login attempts
are fired at the moment of the click. The two
conditions alternate, ``--repeats`` trials each.

    python benchmarks/bench_console_access.py [--repeats 3] [--viewers 40] [--logins 500]
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

import numpy as np

from bro_console.console.access_probe import FloodProcess, StopTiming, press_emergency_stop, served_loop, wait_until
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TINY_SCENE = Path(__file__).parents[1] / "tests" / "loop" / "tiny_box.toml"


def trial(browser, classifier, *, flood: bool, viewers: int, logins: int) -> tuple[StopTiming, dict[str, int]]:
    """One E-STOP press; (its timing, the flood's outcomes)."""
    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(str(TINY_SCENE), 3, settings, classifier=classifier)
    with served_loop(loop) as (console, _controller):
        attack = FloodProcess(console.port) if flood else None
        context = browser.new_context(viewport={"width": 1100, "height": 720})
        try:
            page = context.new_page()
            page.goto(console.url)
            page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=120_000)
            wait_until(lambda: loop.pending()[0] == "retraction", 120.0, "the retraction gate")
            bursts: list[threading.Thread] = []
            if attack is not None:
                attack.idle_viewers(viewers, every_s=10.0)
                wait_until(lambda: sum(attack.outcomes.values()) >= viewers, 120.0, "the tokenless clients")
            timing = press_emergency_stop(
                page, loop, console,
                before_click=None if attack is None else lambda: bursts.append(attack.logins_now(logins)))
            for burst in bursts:
                burst.join(timeout=120)
            return timing, dict(attack.outcomes) if attack is not None else {}
        finally:
            if attack is not None:
                attack.stop()
            context.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--viewers", type=int, default=40)
    parser.add_argument("--logins", type=int, default=500)
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    from bro_console.perception.ensemble import AttachmentEnsemble
    from bro_console.perception.model import AttachmentNet, ModelConfig

    classifier = AttachmentEnsemble(AttachmentNet(ModelConfig(), [0, 1, 2]))
    timings: dict[bool, list[StopTiming]] = {False: [], True: []}
    outcomes: dict[str, int] = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
        try:
            for i in range(args.repeats):
                for flood in (False, True):
                    timing, seen = trial(browser, classifier, flood=flood, viewers=args.viewers, logins=args.logins)
                    timings[flood].append(timing)
                    for k, v in seen.items():
                        outcomes[k] = outcomes.get(k, 0) + v
                    print(f"trial {i + 1} {'flood   ' if flood else 'no flood'}: loop stopped "
                          f"{timing.from_pointerdown * 1000:7.1f} ms after the browser's click, "
                          f"{timing.from_server * 1000:6.1f} ms after the press reached the console "
                          f"({timing.from_click_call * 1000:7.1f} ms after Playwright's click call)", flush=True)
        finally:
            browser.close()
    print()
    for flood, label in ((False, "without the flood"), (True, f"with the flood ({args.viewers} tokenless clients, "
                                                               f"{args.logins} empty logins)")):
        for name, title in (("from_pointerdown", "browser click -> loop stopped"),
                            ("from_server", "press at the console -> loop stopped")):
            values = np.array([getattr(t, name) for t in timings[flood]]) * 1000
            print(f"E-STOP {label}, {title}: median {np.median(values):.1f} ms, max {values.max():.1f} ms "
                  f"({len(values)} presses)")
    print("flood outcomes (all trials):", ", ".join(f"{k}: {v}" for k, v in sorted(outcomes.items())))


if __name__ == "__main__":
    main()
