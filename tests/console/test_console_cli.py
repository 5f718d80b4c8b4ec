"""The console's CLI flags: on by default, off with --headless (unless --console) and with --lockstep,
required by --device console; the default port is the options' (no console is started here)."""

import pytest
from typer.testing import CliRunner

from dualtwin.cli import CONSOLE_PORT, _console_session, app
from dualtwin.console.options import DEFAULT_CONSOLE_PORT
from dualtwin.errors import ConfigError
from dualtwin.twin.scene_config import SceneConfig

runner = CliRunner()


def test_demo_and_operator_offer_the_console_flags():
    for command in ("demo", "operator"):
        result = runner.invoke(app, [command, "--help"], terminal_width=200)
        for flag in ("--console", "--no-console", "--console-host", "--console-port", "--headless"):
            assert flag in result.output, (command, flag)
    assert CONSOLE_PORT == DEFAULT_CONSOLE_PORT


def test_the_console_is_on_by_default_and_headless_implies_no_console():
    scene = SceneConfig()
    session = _console_session(None, False, "127.0.0.1", 9100, "spiral", scene)
    assert session is not None and session.options.port == 9100 and not session.options.device_console
    assert _console_session(None, True, "127.0.0.1", 9100, "spiral", scene) is None
    assert _console_session(False, False, "127.0.0.1", 9100, "spiral", scene) is None
    assert _console_session(True, True, "127.0.0.1", 9100, "spiral", scene) is not None  # asked for
    assert _console_session(None, False, "127.0.0.1", 9100, "console", scene).options.device_console
    exposed = _console_session(None, False, "0.0.0.0", 9100, "spiral", scene)
    assert exposed.options.token is not None


def test_the_virtual_stylus_needs_the_console():
    with pytest.raises(ConfigError, match="--no-console"):
        _console_session(False, False, "127.0.0.1", 9100, "console", SceneConfig())
    with pytest.raises(ConfigError, match="--no-console"):
        _console_session(None, True, "127.0.0.1", 9100, "console", SceneConfig())


def test_lockstep_refuses_an_asked_for_console():
    result = runner.invoke(app, ["demo", "--lockstep", "--console", "--duration", "1"])
    assert result.exit_code == 2 and "--lockstep" in result.output and "--console" in result.output
