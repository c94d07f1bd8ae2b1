"""The console's own login page (``/_bro/login``): a token field whose value is sent once in a request header.

Served by :mod:`bro_console.console.web_guard` with a strict Content-Security-Policy (scripts and styles from
this origin only, no inline code), so the page holds nothing an injected string could run. The script sends
the typed token in the ``X-Bro-Token`` header of one same-origin request to ``/_bro/session``; a custom
header cannot be sent cross-origin without a CORS preflight, which the server never grants. The server's
answer sets the HttpOnly session cookie; the token itself is kept nowhere in the browser.
"""

from __future__ import annotations

import html

LOGIN_PATH = "/_bro/login"
SESSION_PATH = "/_bro/session"
SCRIPT_PATH = "/_bro/login.js"
STYLE_PATH = "/_bro/login.css"
TOKEN_HEADER = "X-Bro-Token"

# What the page says, chosen by the server from a fixed set (the query carries only the key).
MESSAGES = {
    "": "Paste the operator token printed when the console started.",
    "wrong": "Wrong token.",
    "busy": "Too many login attempts: wait a few seconds and try again.",
    "ended": "Your operator session has ended. Log in again to operate.",
    "required": "This console admits operators only: log in with the token.",
}

_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>bro-console: operator login</title>
<link rel="stylesheet" href="{style}">
</head>
<body>
<main>
<h1>bro-console</h1>
<p id="message" role="status">{message}</p>
<form id="login">
<label for="token">Operator token</label>
<input id="token" type="password" autocomplete="off" spellcheck="false" autofocus required>
<button type="submit">Log in</button>
</form>
<p><a href="/">Open the console as a viewer</a></p>
</main>
<script src="{script}"></script>
</body>
</html>
"""

SCRIPT = """"use strict";
document.getElementById("login").addEventListener("submit", async (event) => {
  event.preventDefault();
  const field = document.getElementById("token");
  const message = document.getElementById("message");
  const token = field.value.trim();
  field.value = "";
  let answer;
  try {
    answer = await fetch("%(session)s", {headers: {"%(header)s": token}, credentials: "same-origin",
                                         cache: "no-store", redirect: "error"});
  } catch (error) {
    message.textContent = "The console did not answer.";
    return;
  }
  if (answer.status === 204) {
    window.location.replace("/");
    return;
  }
  message.textContent = answer.status === 429 ? %(busy)s : %(wrong)s;
});
""" % {"session": SESSION_PATH, "header": TOKEN_HEADER, "busy": repr(MESSAGES["busy"]),
       "wrong": repr(MESSAGES["wrong"])}

STYLE = """body { font-family: sans-serif; background: #f4f4f4; margin: 0; }
main { max-width: 26rem; margin: 12vh auto; background: #fff; padding: 1.5rem 2rem; border-radius: 8px;
       box-shadow: 0 1px 4px rgba(0, 0, 0, 0.2); }
label { display: block; margin-bottom: 0.3rem; }
input { width: 100%; box-sizing: border-box; padding: 0.4rem; margin-bottom: 0.8rem; }
button { padding: 0.4rem 1.2rem; }
"""


def login_page(message_key: str) -> str:
    """The login page saying the message for ``message_key`` (unknown keys: the default line)."""
    return _PAGE.format(style=STYLE_PATH, script=SCRIPT_PATH,
                        message=html.escape(MESSAGES.get(message_key, MESSAGES[""])))
