"""Connections come and go without races (issue 24, section 2): a tab that registers and closes at once leaves
nothing behind in any per-tab table and no traceback in the log; every message type a viewer can send
has a budget, camera messages included. Real console, raw websocket clients (``access_probe``)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue

import pytest
import websockets

from bro_console.console import web_guard
from bro_console.console.access_probe import CAMERA, connect, demo_console, encode, login_cookie, until_closed, wait_until

N_CYCLES = 1000
EMPTY = {"panels": 0, "displays": 0, "stored": 0, "overlays": 0, "operators": 0, "display_controls": 0,
         "viewer_connections": 0, "open_connections": 0, "sessions_of": 0,
         "release_tasks": 0, "spent_action": 0, "spent_display": 0, "spent_camera": 0, "spent_other": 0,
         "viser_live_connections": 0}


@pytest.fixture
def console():
    commands: queue.Queue = queue.Queue()
    with demo_console(commands.put, max_viewers=64, viewer_admissions=(1000.0, 1000.0)) as app:
        yield app, commands


def _tables(app) -> dict[str, int]:
    return app.connection_tables()


def test_a_thousand_tabs_that_register_and_close_at_once_leave_nothing_behind(console, caplog, capfd):
    app, _ = console
    caplog.set_level(logging.WARNING)
    outcomes = {"registered": 0, "refused": 0}

    async def cycle() -> None:
        try:
            connection = await connect(app.port, register=False)
        except websockets.InvalidStatus:
            outcomes["refused"] += 1  # over the viewer cap at that moment
            return
        await connection.send(CAMERA)  # viser builds the tab now; it closes before that is done
        await connection.close()
        outcomes["registered"] += 1

    async def cycles() -> None:
        for _ in range(N_CYCLES // 20):
            await asyncio.gather(*(cycle() for _ in range(20)))

    asyncio.run(cycles())
    print(f"\n{N_CYCLES} connections: {outcomes}")
    assert outcomes["registered"] >= N_CYCLES // 2
    wait_until(lambda: not app.server.get_clients() and _tables(app) == EMPTY, 120.0, "every table empty")
    assert _tables(app) == EMPTY
    errors = capfd.readouterr().err
    assert "Traceback" not in errors and "KeyError" not in errors
    assert not [r for r in caplog.records if r.exc_info is not None]


def test_tables_hold_exactly_the_tabs_connected(console):
    app, _ = console

    async def scenario() -> dict[str, int]:
        operator = await connect(app.port, cookie=login_cookie(app.port, app.token))
        viewers = [await connect(app.port) for _ in range(3)]
        wait_until(lambda: app.connection_tables()["displays"] == 4, 60.0, "four tabs built")
        during = _tables(app)
        for viewer in viewers:
            await viewer.close()
        await operator.close()
        return during

    during = asyncio.run(scenario())
    assert during["displays"] == 4 and during["panels"] == 1 and during["operators"] == 1
    assert during["display_controls"] == 3 and during["viewer_connections"] == 3
    wait_until(lambda: _tables(app) == EMPTY, 60.0, "every table empty")


@pytest.mark.parametrize("kind, message, budget", [
    ("camera", CAMERA, 1200),
    ("other", encode("FileTransferPartAck", source_component_uuid=None, transfer_uuid="x", transferred_bytes=0,
                     total_bytes=1), 100),
])
def test_every_message_type_from_a_viewer_has_a_budget(console, kind, message, budget):
    app, commands = console

    async def flood() -> tuple[int | None, int, bool]:
        operator = await connect(app.port, cookie=login_cookie(app.port, app.token))
        viewer = await connect(app.port)
        sent = 0
        with contextlib.suppress(websockets.ConnectionClosed):
            for _ in range(budget + 200):
                await viewer.send(message)
                await operator.send(message)  # an operator's messages have no budget
                sent += 1
        code = await until_closed(viewer)
        operator_open = operator.state is websockets.State.OPEN
        await operator.close()
        return code, sent, operator_open

    code, sent, operator_open = asyncio.run(flood())
    assert code == web_guard.CLOSE_VIEWER_BUDGET and sent > budget
    assert operator_open
    assert [k for k, _ in app.guard.events].count(f"viewer-budget-{kind}") == 1
    assert commands.empty()


def test_viewer_admissions_are_rate_limited():
    """Each admitted viewer costs a scene replay on the event loop that carries the E-STOP: a burst of 20
    viewer handshakes gets the burst of 8 in, the rest are refused (503, Retry-After) until tokens refill."""
    with demo_console(queue.Queue().put, max_viewers=64, viewer_admissions=(8.0, 0.5)) as app:
        async def burst() -> tuple[int, list[int]]:
            results = await asyncio.gather(*(connect(app.port) for _ in range(20)), return_exceptions=True)
            admitted = [r for r in results if not isinstance(r, BaseException)]
            refused = [r.response.status_code for r in results if isinstance(r, websockets.InvalidStatus)]
            for connection in admitted:
                await connection.close()
            return len(admitted), refused

        admitted, refused = asyncio.run(burst())
        assert admitted == 8 and refused == [503] * 12
        assert [k for k, _ in app.guard.events].count("viewer-rate") == 12


def test_a_refused_viewer_that_leaves_during_the_refusal_delay_leaves_no_traceback(caplog, capfd):
    """A viewer over the cap is answered 503 only after the refusal delay; one that gives up meanwhile (a page
    closed, a flood that reconnects at once) must end quietly, not as websockets' "unexpected internal error"
    traceback from answering a connection that is gone."""
    caplog.set_level(logging.WARNING)
    with demo_console(lambda _command: None, max_viewers=1, refusal_delay_s=0.3) as app:

        async def leave_early() -> int:
            admitted = await connect(app.port)  # the one viewer the cap allows
            left = 0
            for _ in range(10):
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(connect(app.port), timeout=0.05)  # gives up before the 503
                left += 1
            with pytest.raises(websockets.InvalidStatus):  # one that waits is refused, as before
                await connect(app.port)
            await asyncio.sleep(0.5)  # every delayed answer has come due
            await admitted.close()
            return left

        assert asyncio.run(leave_early()) == 10
        assert [k for k, _ in app.guard.events].count("viewer-cap") >= 11
    errors = capfd.readouterr().err
    assert "Traceback" not in errors and "unexpected internal error" not in errors
    assert not [r for r in caplog.records if r.exc_info is not None]
