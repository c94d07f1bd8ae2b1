"""One normalised path for every guard decision, the one viser serves (issue 24, section 3): every spelling of
the page path is redirected away from ``?websocket=``, refused in a frame and served with the CSP."""

from __future__ import annotations

import queue
from pathlib import Path

import pytest
import viser

from bro_console.console.access_probe import demo_console, http_get
from bro_console.console.shortcuts import with_shortcuts
from bro_console.console.web_guard import PAGE_FILE, served_file

VISER_PAGE = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()
"""viser's page as viser ships it (the console serves it with its page script and E-STOP endpoint port in it)."""
SPELLINGS = ("/", "/index.html", "//", "/./", "/.//index.html", "/%69ndex.html", "/%2e/", "//index.html",
             "/index.html/", "/%5Cindex.html", "/./%2E//index.html", "/%2F")


@pytest.fixture(scope="module")
def console():
    with demo_console(queue.Queue().put) as app:
        yield app


@pytest.mark.parametrize("spelling", SPELLINGS)
def test_every_spelling_of_the_page_is_the_page_to_viser_and_to_the_guard(console, spelling):
    assert served_file(spelling) == PAGE_FILE
    status, headers, body = http_get(console.port, spelling, {"Accept-Encoding": "identity"})
    assert (status, body == with_shortcuts(VISER_PAGE, console.guard.stop_port)) == (200, True)  # viser serves its page for it (no byte diff of a page)...
    assert "frame-ancestors 'none'" in headers["Content-Security-Policy"]  # ...and the guard knows it is the page


@pytest.mark.parametrize("spelling", SPELLINGS)
def test_websocket_parameter_is_redirected_away_for_every_spelling(console, spelling):
    for query in ("?websocket=ws://evil.example/", "?%77ebsocket=ws://evil.example/&x=1",
                  "?playbackPath=http://evil.example/r.viser"):
        status, headers, _ = http_get(console.port, spelling + query)
        assert status == 303 and "evil" not in headers["Location"], (spelling, query)


@pytest.mark.parametrize("spelling", SPELLINGS)
def test_the_page_is_refused_in_a_frame_for_every_spelling(console, spelling):
    status, _, body = http_get(console.port, spelling, {"Sec-Fetch-Dest": "iframe"})
    assert (status, body == with_shortcuts(VISER_PAGE, console.guard.stop_port)) == (403, False)


def test_traversal_is_404_for_both():
    assert served_file("/../etc/passwd") is None and served_file("/%2e%2e/x") is None
