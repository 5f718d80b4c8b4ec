"""The console's token: every HTTP request and websocket handshake without it is refused with 403.

viser serves its page and its websocket on one port through `websockets.asyncio.server.serve`, with a
`process_request` hook of its own (it serves the page's files) and no hook for the application. So while
the `ViserServer` starts, `token_gate` wraps that `serve` to put `TokenCheck` in front of viser's hook:
the check runs in the handshake, before viser sees a request, so a refused client never becomes a viser
client and receives no scene. It is restored as soon as the server is up, and the gate fails closed: if
viser did not start its server through the wrapped `serve`, `token_gate` raises instead of serving open.

The page carries the token in its URL (`?token=…`). viser's page opens its websocket on the page's URL
without the query string, so the first page request that carries the token also sets an HttpOnly,
SameSite=Strict cookie, which the browser then sends with the page's files and the websocket handshake.

`opening_timeout` bounds, through the same `serve`, how long a connection may stay open without its first
request. A browser keeps spare connections open that it may never use (Chromium opens them ahead of the
page's requests); websockets waits 10 s for each one's handshake, and viser's `stop()` waits for its server
until then (up to 1 + 5 s, measured: 6.0 s with one idle connection, 0.01 s with none), so a console
closed with a browser on it took 6 s to stop, and `dualtwin demo` with a page open took 3.6 s from its
last progress line to its summary (1.0 s now).
"""

from __future__ import annotations

import contextlib
import hmac
import http
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qs, urlsplit

from dualtwin.errors import DualTwinError

COOKIE_NAME = "dualtwin_console_token"
REFUSAL = (
    "This DualTwin console needs its token: open the URL that `dualtwin` printed when it started "
    "(it ends in ?token=...).\n"
)


def _same(given: str | None, token: str) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), token.encode())


@dataclass(frozen=True)
class TokenCheck:
    """Decides whether one request (its path with the query, its headers) carries the console's token."""

    token: str

    def query_token(self, path: str) -> str | None:
        """Return the `token` parameter of the request path's query, or None."""
        values = parse_qs(urlsplit(path).query).get("token")
        return values[0] if values else None

    def cookie_token(self, cookie_header: str | None) -> str | None:
        """Return the console's cookie from a `Cookie` header, or None."""
        if not cookie_header:
            return None
        cookies = SimpleCookie()
        try:
            cookies.load(cookie_header)
        except CookieError:
            return None
        morsel = cookies.get(COOKIE_NAME)
        return morsel.value if morsel is not None else None

    def allows(self, path: str, cookie_header: str | None) -> bool:
        """Return whether the request may pass: the token in the query or in the console's cookie."""
        return _same(self.query_token(path), self.token) or _same(
            self.cookie_token(cookie_header), self.token
        )

    def set_cookie(self) -> str:
        """Return the `Set-Cookie` value that lets the page's later requests (and websocket) pass."""
        return f"{COOKIE_NAME}={self.token}; Path=/; HttpOnly; SameSite=Strict"

    def wrap(self, inner: Callable | None) -> Callable:
        """Return a websockets `process_request` hook: refuse without the token, else call `inner`."""

        def process_request(connection, request):
            cookie = request.headers.get("Cookie")
            if not self.allows(request.path, cookie):
                return connection.respond(http.HTTPStatus.FORBIDDEN, REFUSAL)
            response = inner(connection, request) if inner is not None else None
            if response is not None and _same(self.query_token(request.path), self.token):
                response.headers["Set-Cookie"] = self.set_cookie()
            return response

        return process_request


@contextlib.contextmanager
def token_gate(token: str | None) -> Iterator[None]:
    """While the block starts a `ViserServer`, make its server refuse requests without `token`.

    No token: nothing changes (a loopback console). DualTwinError when the block started no server
    through `websockets.asyncio.server.serve` (a viser that serves another way must not run open).
    """
    if token is None:
        yield
        return
    with wrapping_viser_requests(
        TokenCheck(token).wrap,
        "the console could not put its token check in front of viser's server (this viser does not "
        "serve through websockets.asyncio.server.serve): refusing to serve without a token. Bind it to "
        "127.0.0.1 (the default --console-host), or pin viser to the version in pyproject.toml",
    ):
        yield


# How long a connection may stay open before its first request (its websocket handshake or a page file). A
# browser sends it as soon as it has connected; 3 s leaves a loaded machine's console time to read it.
OPENING_TIMEOUT_S = 3.0


@contextlib.contextmanager
def opening_timeout(timeout_s: float = OPENING_TIMEOUT_S) -> Iterator[None]:
    """While the block starts a `ViserServer`, make its server drop a connection that has sent no request
    within timeout_s (a browser's spare connection), so that stopping the server waits for none longer.

    DualTwinError when the block started no server through `websockets.asyncio.server.serve`.
    """

    def bounded(kwargs: dict) -> None:
        kwargs["open_timeout"] = timeout_s

    with _wrapping_viser_serve(
        bounded,
        "the console could not bound its server's opening handshakes (this viser does not serve through "
        "websockets.asyncio.server.serve): pin viser to the version in pyproject.toml",
    ):
        yield


@contextlib.contextmanager
def wrapping_viser_requests(wrap, failure: str) -> Iterator[None]:
    """While the block starts a `ViserServer`, give its server `wrap(process_request)` as its request hook.

    Raises DualTwinError(failure) when the block started no server through
    `websockets.asyncio.server.serve`.
    """

    def hooked(kwargs: dict) -> None:
        kwargs["process_request"] = wrap(kwargs.get("process_request"))

    with _wrapping_viser_serve(hooked, failure):
        yield


@contextlib.contextmanager
def _wrapping_viser_serve(change: Callable[[dict], None], failure: str) -> Iterator[None]:
    """While the block starts a `ViserServer`, call change(kwargs) on the arguments its server starts with.

    The one place the console reaches into viser's server (the token gate, the page script, the opening
    timeout). Raises DualTwinError(failure) when the block started no server through
    `websockets.asyncio.server.serve`.
    """
    import websockets.asyncio.server as ws_server

    original = ws_server.serve
    wrapped_calls = []

    def serve(*args, **kwargs):
        change(kwargs)
        wrapped_calls.append(True)
        return original(*args, **kwargs)

    ws_server.serve = serve
    try:
        yield
    finally:
        ws_server.serve = original
    if not wrapped_calls:
        raise DualTwinError(failure)
