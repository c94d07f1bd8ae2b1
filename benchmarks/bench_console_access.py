"""E-STOP latency through the console's access layer, with and without a tokenless flood, in one run.

Each trial starts a simulated dissection loop (the tiny box scene of the tests, an untrained ensemble) behind
a console, opens the operator URL in headless Chromium, waits for the retraction gate and clicks EMERGENCY
STOP; the latency is from the browser's pointerdown on the button to ``loop.emergency_stopped`` (and, for
reference, from Playwright's ``click`` call, which first waits for the button to be stable). The press takes
both of its paths (viser's event loop and the console's E-STOP endpoint); each trial says which came first. With the
flood (a process of its own, as an attacker's would be), 40 tokenless websocket clients (the console's own
Origin: the most a web page can do) connect and reconnect every 10 s, and 500 empty login attempts are fired
at the moment of the click. With ``--register`` (issue 24) the clients are tabs that register: each sends a
camera message, so viser builds it a tab and streams it the scene, which it reads like a browser, and a
refused one retries after 50 ms, and a third condition runs the same flood against a console without the
viewer admission limit and refusal delay (every retry admitted up to the cap, refusals answered at once, as
before issue 24), and a fourth the same flood against a console that does not settle its heap at start (as
before this change: ``controller.settle_the_heap`` skipped and the process's frozen objects unfrozen, so every
full garbage collection scans the ~440,000 objects the console was built from, holding the interpreter lock
for up to half a second). The status latency is from
the pointerdown to the page's status line showing the stop. The conditions alternate, ``--repeats`` trials each.

With ``--raw-probes N`` it then also probes the E-STOP endpoint N times without the browser's help, in the
trials' setting (the loop at its gate, the operator's tab open) under the same registering flood and login
bursts: a plain socket connects, sends a POST the endpoint refuses (a foreign
Origin, so nothing is pressed) and reads the answer; it prints connect, arrival at the endpoint's thread and
answer times. Slow presses that the browser shows and these probes do not lie in the browser's path.

    python benchmarks/bench_console_access.py [--repeats 3] [--viewers 40] [--logins 500] [--register]
        [--raw-probes 40]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
from unittest import mock
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bro_console.console import controller as controller_module
from bro_console.console.access_probe import (EndpointStages, FloodProcess, StopTiming, press_emergency_stop, served_loop,
                                              wait_until)
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TINY_SCENE = Path(__file__).parents[1] / "tests" / "loop" / "tiny_box.toml"


UNLIMITED = {"viewer_admissions": (1e9, 1e9), "refusal_delay_s": 0.0}
"""Viewer admissions without a limit and refusals answered at once (the console before issue 24)."""


@contextlib.contextmanager
def _at_the_gate(browser, classifier, *, flood: bool, viewers: int, register: bool,
                 admissions: dict[str, object] | None = None, settled: bool = True):
    """A simulated loop waiting at its retraction gate behind a console (``admissions``: the console's viewer
    admission options, None: its defaults; ``settled``: False, a console that does not settle its heap, with
    the objects earlier trials froze unfrozen), the operator's tab open in Chromium and, with ``flood``, the
    tokenless clients connected; yields (loop, console, page, the flood or None)."""
    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(str(TINY_SCENE), 3, settings, classifier=classifier)
    if not settled:
        gc.unfreeze()
    unsettled = mock.patch.object(controller_module, "settle_the_heap", lambda: None)
    with unsettled if not settled else contextlib.nullcontext(), \
            served_loop(loop, **(admissions or {})) as (console, _controller):
        attack = FloodProcess(console.port) if flood else None
        context = browser.new_context(viewport={"width": 1100, "height": 720})
        try:
            page = context.new_page()
            page.goto(console.url)
            page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=120_000)
            wait_until(lambda: loop.pending()[0] == "retraction", 120.0, "the retraction gate")
            if attack is not None:
                attack.idle_viewers(viewers, every_s=10.0, register=register)
                wait_until(lambda: sum(attack.outcomes.values()) >= viewers, 120.0, "the tokenless clients")
                if register:
                    time.sleep(3.0)  # the tabs built, streamed to and refused and retrying by the click
            yield loop, console, page, attack
        finally:
            if attack is not None:
                attack.stop()
            context.close()


def trial(browser, classifier, *, flood: bool, viewers: int, logins: int, register: bool,
          admissions: dict[str, object] | None = None, settled: bool = True) -> tuple[StopTiming, dict[str, int]]:
    """One E-STOP press; (its timing, the flood's outcomes)."""
    with _at_the_gate(browser, classifier, flood=flood, viewers=viewers, register=register,
                      admissions=admissions, settled=settled) as (loop, console, page, attack):
        bursts: list[threading.Thread] = []
        timing = press_emergency_stop(
            page, loop, console,
            before_click=None if attack is None else lambda: bursts.append(attack.logins_now(logins)))
        for burst in bursts:
            burst.join(timeout=120)
        return timing, dict(attack.outcomes) if attack is not None else {}


def raw_probes(browser, classifier, n: int, viewers: int, logins: int, delay_s: float) -> None:
    """``n`` socket probes of the E-STOP endpoint under the registering flood, in the trials' setting
    (module docstring), each ``delay_s`` after its burst of ``logins`` starts."""
    times = []
    with _at_the_gate(browser, classifier, flood=True, viewers=viewers, register=True) as (_, console, _page, attack):
        endpoint = console.stop_endpoint
        request = (f"POST /_bro/estop HTTP/1.1\r\nHost: 127.0.0.1:{endpoint.port}\r\n"
                   "Origin: http://attacker.example\r\nContent-Length: 4\r\n\r\nstop").encode()
        for _ in range(n):
            burst = attack.logins_now(logins)
            time.sleep(delay_s)  # where a browser's press falls in the burst (Playwright's click call takes ~70 ms)
            t0 = time.time()
            with socket.create_connection(("127.0.0.1", endpoint.port), timeout=30) as probe:
                connected = time.time()
                probe.sendall(request)
                probe.recv(4096)
                answered = time.time()
            times.append((connected - t0, (endpoint.arrived_at or t0) - t0, answered - t0))
            burst.join(timeout=120)
    ms = np.array(times) * 1000
    for column, title in enumerate(("connected", "at the endpoint's thread", "answered")):
        print(f"raw probe under the flood ({viewers} registering tabs, {logins} logins per probe; loop at its "
              f"gate, operator tab open, {delay_s * 1000:.0f} ms into each burst), {title}: median {np.median(ms[:, column]):.1f} ms, "
              f"max {ms[:, column].max():.1f} ms, over 100 ms {int((ms[:, column] > 100).sum())} of {n}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--viewers", type=int, default=40)
    parser.add_argument("--logins", type=int, default=500)
    parser.add_argument("--register", action="store_true", help="the clients register as tabs (issue 24)")
    parser.add_argument("--raw-probes", type=int, default=0, help="then probe the endpoint this often without a browser")
    parser.add_argument("--probe-delay-ms", type=float, default=70.0,
                        help="each raw probe this long after its login burst starts (a browser press lands ~70 ms in)")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    from bro_console.perception.ensemble import AttachmentEnsemble
    from bro_console.perception.model import AttachmentNet, ModelConfig

    classifier = AttachmentEnsemble(AttachmentNet(ModelConfig(), [0, 1, 2]))
    conditions = [("none", False, None, True), ("flood", True, None, True)] + (
        [("unlimited", True, UNLIMITED, True), ("unsettled", True, None, False)] if args.register else [])
    timings: dict[str, list[StopTiming]] = {name: [] for name, _, _, _ in conditions}
    outcomes: dict[str, int] = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
        try:
            for i in range(args.repeats):
                for name, flood, admissions, settled in conditions:
                    timing, seen = trial(browser, classifier, flood=flood, viewers=args.viewers, logins=args.logins,
                                         register=args.register, admissions=admissions, settled=settled)
                    timings[name].append(timing)
                    for k, v in seen.items():
                        outcomes[f"{name}: {k}"] = outcomes.get(f"{name}: {k}", 0) + v
                    print(f"trial {i + 1} {name:<9}: loop stopped "
                          f"{timing.from_pointerdown * 1000:7.1f} ms after the browser's click, "
                          f"{timing.from_server * 1000:6.1f} ms after the press reached the console "
                          f"({timing.from_click_call * 1000:7.1f} ms after Playwright's click call); status "
                          f"{_ms(timing.status_from_pointerdown)} after the click; first path: {timing.first_path}"
                          + _stages(timing.endpoint), flush=True)
            if args.raw_probes:
                raw_probes(browser, classifier, args.raw_probes, args.viewers, args.logins,
                           args.probe_delay_ms / 1000)
        finally:
            browser.close()
    print()
    clients = f"{args.viewers} tokenless {'tabs that register' if args.register else 'clients'}"
    labels = {"none": "without the flood", "flood": f"with the flood ({clients}, {args.logins} empty logins)",
              "unlimited": "with the same flood, admissions unlimited, refusals at once (before issue 24)",
              "unsettled": "with the same flood, a console that does not settle its heap (before this change)"}
    for flood, label in labels.items():
        if flood not in timings:
            continue
        for name, title in (("from_pointerdown", "browser click -> loop stopped"),
                            ("from_server", "press at the console -> loop stopped")):
            values = np.array([getattr(t, name) for t in timings[flood]]) * 1000
            print(f"E-STOP {label}, {title}: median {np.median(values):.1f} ms, max {values.max():.1f} ms "
                  f"({len(values)} presses)")
        shown = [t.status_from_pointerdown for t in timings[flood]]
        seen = np.array([v for v in shown if v is not None]) * 1000
        if len(seen):
            print(f"E-STOP {label}, browser click -> status shows the stop: median {np.median(seen):.1f} ms, "
                  f"max {seen.max():.1f} ms ({len(seen)} of {len(shown)} seen)")
        first = Counter(t.first_path for t in timings[flood])
        print(f"E-STOP {label}, the path that reached the console first: "
              + ", ".join(f"{path} {count}" for path, count in sorted(first.items())))
    print("flood outcomes (all trials):", ", ".join(f"{k}: {v}" for k, v in sorted(outcomes.items())))


def _ms(seconds: float | None) -> str:
    return "not seen" if seconds is None else f"{seconds * 1000:.1f} ms"


def _stages(stages: EndpointStages | None) -> str:
    """The endpoint path's stages after the click (where a slow press spent its time)."""
    if stages is None:
        return "; endpoint path: no request seen"
    return (f"; endpoint path after the click: fetch {_ms(stages.fetch_started)}, request sent "
            f"{_ms(stages.request_sent)}, at the endpoint {_ms(stages.reached_endpoint)}, "
            f"pressed {_ms(stages.pressed)}")


if __name__ == "__main__":
    main()
