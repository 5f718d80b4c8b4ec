"""Two pages' widgets on one server, their handlers fired as viser fires them (no browser): the watcher's
controls are disabled and refused, its STOP counts, and the server's own assignments request nothing."""

import contextlib
import io
from types import SimpleNamespace

import pytest
from viser._gui_handles import GuiEvent

from dualtwin.console.arbitration import ControlArbiter
from dualtwin.console.controls import ConsoleControls
from dualtwin.console.heartbeat import PageHeartbeat
from dualtwin.console.page import ConsolePage
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.runtime.clock import SimulatedClock

OPERATOR, WATCHER = 1, 2


def _fire(handle, client_id: int | None) -> None:
    """Run a widget's callbacks as viser does for a page's event (client_id None: the server's own)."""
    for callback in list(handle._impl.update_cb):
        callback(GuiEvent(client=None, client_id=client_id, target=handle))


@pytest.fixture
def pages():
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    with ConsoleInputChannel.create() as channel:
        clock = SimulatedClock()
        holder = {}
        arbiter = ControlArbiter(on_change=lambda old, new: holder["c"].controller_changed(old, new))
        controls = ConsoleControls(channel, arbiter, PageHeartbeat(0.5, clock), clock, device_console=True)
        holder["c"] = controls
        made = {}
        for client_id in (OPERATOR, WATCHER):
            client = SimpleNamespace(client_id=client_id, gui=server.gui, scene=server.scene)
            # One gizmo: the fake pages share the server's scene (a real page has a scene of its own).
            made[client_id] = ConsolePage(
                client,
                controls,
                device_console=client_id == OPERATOR,
                video_panel=False,
                reset_camera=lambda c: None,
            )
            arbiter.connected(client_id)
        for page in made.values():
            page.set_role(controls=arbiter.controls(page.client_id), free=arbiter.controller is None)
        yield made, controls, channel
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def test_the_watchers_controls_are_disabled_and_its_stop_is_not(pages):
    made, _, _ = pages
    operator, watcher = made[OPERATOR], made[WATCHER]
    assert not operator.deadman.disabled and not operator.home.disabled and operator.gizmo.visible
    assert watcher.deadman.disabled and watcher.home.disabled and watcher.scaling.disabled
    assert not watcher.stop.disabled
    assert all(not command.disabled for command in operator.nudges)
    operator.set_role(controls=False, free=True)  # as when another page takes control
    assert not operator.gizmo.visible and all(command.disabled for command in operator.nudges)
    assert watcher.take.visible and watcher.take.disabled  # control is held: nothing to take


def test_a_page_event_reaches_the_commands_record(pages):
    made, _, channel = pages
    operator = made[OPERATOR]
    operator.scaling.value = "micro"  # the server's assignment: no request ...
    assert channel.read_commands().scaling_preset is None
    _fire(operator.scaling, OPERATOR)  # ... the page's event: the request
    assert channel.read_commands().scaling_preset == "micro"
    _fire(operator.home, OPERATOR)
    _fire(operator.stop, OPERATOR)
    commands = channel.read_commands()
    assert (commands.home_count, commands.stop_count) == (1, 1)


def test_a_watchers_event_is_refused_and_its_widget_put_back(pages):
    made, controls, channel = pages
    watcher = made[WATCHER]
    watcher.deadman._impl.value = True  # what the page's click made of it
    _fire(watcher.deadman, WATCHER)
    assert not controls.deadman_held and not channel.read_stylus().deadman_held
    assert watcher.deadman.value is False
    _fire(watcher.stop, WATCHER)
    assert channel.read_commands().stop_count == 1
    watcher.show_preset("micro")  # loop 1 runs in micro
    watcher.scaling._impl.value = "macro"  # the watcher picks macro ...
    _fire(watcher.scaling, WATCHER)
    assert channel.read_commands().scaling_preset is None  # ... refused
    assert watcher.scaling.value == "micro"  # and the dropdown shows the preset in force again


def test_take_control_after_release(pages):
    made, controls, _ = pages
    _fire(made[OPERATOR].release, OPERATOR)
    assert controls.arbiter.controller is None
    _fire(made[WATCHER].take, WATCHER)
    assert controls.arbiter.controller == WATCHER
