"""The console's token: a page or websocket without it is refused (403) before viser sees it; with it in
the URL, the page gets a cookie that lets its files and its websocket through. And where it binds."""

import contextlib
import io
import urllib.error
import urllib.request

import pytest
import websockets.exceptions
import websockets.sync.client

from dualtwin.console.access import COOKIE_NAME, TokenCheck, token_gate
from dualtwin.console.options import ConsoleOptions
from dualtwin.errors import ConfigError, DualTwinError

TOKEN = "a-console-token-of-some-length"


def test_loopback_needs_no_token_and_any_other_host_gets_one():
    assert ConsoleOptions().token is None
    assert ConsoleOptions().page_url() == "http://127.0.0.1:8090/"
    exposed = ConsoleOptions(host="0.0.0.0", port=8091)
    assert exposed.token is not None and len(exposed.token) >= 16
    assert exposed.page_url().endswith(f":8091/?token={exposed.token}")
    assert (
        ConsoleOptions(host="192.168.1.5", token=TOKEN).page_url()
        == f"http://192.168.1.5:8090/?token={TOKEN}"
    )
    with pytest.raises(ConfigError):
        ConsoleOptions(token="short")
    with pytest.raises(ConfigError, match="--console-port"):
        ConsoleOptions(port=70000)


def test_token_check_takes_the_query_or_the_cookie():
    check = TokenCheck(TOKEN)
    assert check.allows(f"/?token={TOKEN}", None)
    assert check.allows("/assets/index.js", f"other=1; {COOKIE_NAME}={TOKEN}")
    assert not check.allows("/", None)
    assert not check.allows("/?token=wrong", None)
    assert not check.allows("/", f"{COOKIE_NAME}=wrong")
    assert not check.allows("/", "garbage;;=")


@pytest.fixture(scope="module")
def gated_server():
    import viser

    with token_gate(TOKEN), contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def _get(url: str, cookie: str | None = None):
    request = urllib.request.Request(url, headers={"Cookie": cookie} if cookie else {})
    return urllib.request.urlopen(request, timeout=10)


def test_the_page_without_its_token_is_refused(gated_server):
    with pytest.raises(urllib.error.HTTPError) as refused:
        _get(f"http://127.0.0.1:{gated_server.get_port()}/")
    assert refused.value.code == 403
    assert b"token" in refused.value.read()


def test_the_page_with_its_token_sets_the_cookie_for_the_rest(gated_server):
    port = gated_server.get_port()
    with _get(f"http://127.0.0.1:{port}/?token={TOKEN}") as response:
        assert response.status == 200
        cookie = response.headers["Set-Cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}={TOKEN};") and "HttpOnly" in cookie
    with _get(f"http://127.0.0.1:{port}/index.html", cookie=cookie.split(";")[0]) as response:
        assert response.status == 200


def _subprotocol() -> str:
    import viser

    return f"viser-v{viser.__version__}"


def test_a_websocket_without_the_token_is_refused_before_viser_sees_it(gated_server):
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        websockets.sync.client.connect(
            f"ws://127.0.0.1:{gated_server.get_port()}", subprotocols=[_subprotocol()], open_timeout=10
        )
    assert refused.value.response.status_code == 403
    assert gated_server.get_clients() == {}


def test_a_websocket_with_the_cookie_connects(gated_server):
    with websockets.sync.client.connect(
        f"ws://127.0.0.1:{gated_server.get_port()}",
        subprotocols=[_subprotocol()],
        additional_headers={"Cookie": f"{COOKIE_NAME}={TOKEN}"},
        open_timeout=10,
    ) as connection:
        assert connection.recv(timeout=10)  # viser's first messages: the connection was accepted


def test_the_gate_fails_closed_when_no_server_starts_through_it():
    with pytest.raises(DualTwinError, match="refusing to serve without a token"), token_gate(TOKEN):
        pass
