"""The E-STOP endpoint (issue 24, section 1), attacked over plain HTTP: only the console page's own origin with
a live operator cookie presses it; everything else is refused with nothing pressed; a flood of tokenless
requests and a pile of idle connections leave it working."""

from __future__ import annotations

import http.client
import queue
import socket
import threading

import pytest
from waits import wait_until

from bro_console.console.access_probe import demo_console, login_cookie
from bro_console.console.stop_endpoint import MAX_BODY_BYTES, MAX_CONCURRENT, REQUEST_TIMEOUT_S, STOP_PATH
from bro_console.loop import commands as oc


@pytest.fixture
def console():
    commands: queue.Queue = queue.Queue()
    with demo_console(commands.put) as app:
        yield app, commands


def _post(port: int, *, headers: dict[str, str], path: str = STOP_PATH, body: bytes = b"stop",
          method: str = "POST") -> tuple[int, http.client.HTTPMessage]:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        connection.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for name, value in headers.items():
            for one in value.split("\n"):  # a value with a newline: the header sent twice
                connection.putheader(name, one)
        if method == "POST":
            connection.putheader("Content-Length", str(len(body)))
        connection.endheaders(body if method == "POST" else None)
        response = connection.getresponse()
        response.read()
        return response.status, response.headers
    finally:
        connection.close()


def _stops(commands: queue.Queue) -> list[oc.EmergencyStop]:
    taken = []
    while not commands.empty():
        taken.append(commands.get_nowait())
    return [c for c in taken if isinstance(c, oc.EmergencyStop)]


def test_the_page_origin_with_a_live_session_presses_and_the_answer_waits_for_the_stop(console):
    app, commands = console
    cookie, origin = login_cookie(app.port, app.token), f"http://127.0.0.1:{app.port}"
    endpoint = app.stop_endpoint.port
    status, headers = _post(endpoint, headers={"Host": f"127.0.0.1:{endpoint}", "Origin": origin, "Cookie": cookie})
    assert status == 204  # answered once the line had carried the stop out
    assert headers["Access-Control-Allow-Origin"] == origin and headers["Access-Control-Allow-Credentials"] == "true"
    (stop,) = _stops(commands)
    (label,) = app.sessions.labels
    assert stop.operator == f"console:{label}/estop-endpoint" and app.stop_endpoint.presses == 1
    # localhost is the same console as 127.0.0.1 (both accepted hosts, the console's port).
    status, _ = _post(endpoint, headers={"Host": f"localhost:{endpoint}", "Origin": f"http://localhost:{app.port}",
                                         "Cookie": cookie})
    assert status == 204 and len(_stops(commands)) == 1


def test_every_other_request_is_refused_and_presses_nothing(console):
    app, commands = console
    cookie, origin = login_cookie(app.port, app.token), f"http://127.0.0.1:{app.port}"
    endpoint = app.stop_endpoint.port
    host = f"127.0.0.1:{endpoint}"
    good = {"Host": host, "Origin": origin, "Cookie": cookie}
    other_port = f"http://127.0.0.1:{endpoint}"  # a page on another port of this host gets the cookie too
    cases = {
        "no cookie": ({"Host": host, "Origin": origin}, {}, 403),
        "a foreign site": ({**good, "Origin": "http://evil.example"}, {}, 403),
        "another port of this host": ({**good, "Origin": other_port}, {}, 403),
        "an opaque origin": ({**good, "Origin": "null"}, {}, 403),
        "no Origin": ({"Host": host, "Cookie": cookie}, {}, 403),
        "two Origins": ({**good, "Origin": f"{origin}\n{origin}"}, {}, 403),
        "an https origin": ({**good, "Origin": f"https://127.0.0.1:{app.port}"}, {}, 403),
        "a rebinding Host": ({**good, "Host": f"evil.example:{endpoint}"}, {}, 403),
        "no Host": ({"Origin": origin, "Cookie": cookie}, {}, 403),
        "a forged cookie": ({**good, "Cookie": f"{cookie.split('=')[0]}=forged"}, {}, 403),
        "another path": (good, {"path": "/_bro/estop/"}, 404),
        "a query": (good, {"path": STOP_PATH + "?x=1"}, 404),
        "GET": (good, {"method": "GET"}, 405),
        "OPTIONS": (good, {"method": "OPTIONS"}, 405),
        "a large body": (good, {"body": b"x" * (MAX_BODY_BYTES + 1)}, 413),
    }
    for name, (headers, options, expected) in cases.items():
        status, answer = _post(endpoint, headers=headers, **options)
        assert status == expected, name
        assert answer.get("Access-Control-Allow-Origin") in (None, origin), name  # never a foreign one
    assert _stops(commands) == [] and app.stop_endpoint.presses == 0
    # After logging out, the same cookie presses nothing.
    app.guard.end_session(next(iter(app.sessions.labels)))
    assert _post(endpoint, headers=good)[0] == 403 and _stops(commands) == []


def test_a_flood_of_tokenless_posts_and_idle_connections_leave_the_endpoint_working(console):
    app, commands = console
    cookie, origin = login_cookie(app.port, app.token), f"http://127.0.0.1:{app.port}"
    endpoint = app.stop_endpoint.port
    good = {"Host": f"127.0.0.1:{endpoint}", "Origin": origin, "Cookie": cookie}
    statuses: list[int] = []

    def tokenless() -> None:
        for _ in range(25):
            try:
                statuses.append(_post(endpoint, headers={"Host": good["Host"], "Origin": origin})[0])
            except OSError:  # closed at once while every slot was busy
                statuses.append(0)

    flood = [threading.Thread(target=tokenless) for _ in range(8)]
    for thread in flood:
        thread.start()
    for thread in flood:
        thread.join(timeout=120)
    assert len(statuses) == 200 and set(statuses) <= {403, 0} and _stops(commands) == []
    # Idle connections (they send nothing) hold a slot each for at most REQUEST_TIMEOUT_S; past the cap
    # they are closed at once. Once they time out, the operator's press goes through.
    idle = [socket.create_connection(("127.0.0.1", endpoint)) for _ in range(MAX_CONCURRENT + 4)]
    try:
        def pressed() -> bool:
            try:
                return _post(endpoint, headers=good)[0] == 204
            except OSError:
                return False

        wait_until(pressed, 4 * REQUEST_TIMEOUT_S + 10, "the press after the idle connections timed out")
    finally:
        for connection in idle:
            connection.close()
    assert len(_stops(commands)) == 1
