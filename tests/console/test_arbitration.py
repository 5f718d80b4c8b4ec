"""One page controls at a time: two fake clients connect, take, release and leave."""

from dualtwin.console.arbitration import ControlArbiter

FIRST, SECOND = 7, 8


def _arbiter():
    changes = []
    return ControlArbiter(on_change=lambda old, new: changes.append((old, new))), changes


def test_the_first_page_controls_and_the_second_watches():
    arbiter, changes = _arbiter()
    assert arbiter.connected(FIRST)
    assert not arbiter.connected(SECOND)
    assert arbiter.controller == FIRST
    assert arbiter.controls(FIRST) and not arbiter.controls(SECOND)
    assert arbiter.clients() == {FIRST, SECOND}
    assert changes == [(None, FIRST)]


def test_a_watcher_cannot_take_control_while_it_is_held():
    arbiter, changes = _arbiter()
    arbiter.connected(FIRST)
    arbiter.connected(SECOND)
    assert not arbiter.take(SECOND)
    assert not arbiter.release(SECOND)
    assert arbiter.controller == FIRST
    assert changes == [(None, FIRST)]


def test_a_released_control_can_be_taken_by_the_watcher():
    arbiter, changes = _arbiter()
    arbiter.connected(FIRST)
    arbiter.connected(SECOND)
    assert arbiter.release(FIRST)
    assert arbiter.controller is None
    assert arbiter.take(SECOND)
    assert arbiter.controller == SECOND
    assert not arbiter.take(FIRST)
    assert changes == [(None, FIRST), (FIRST, None), (None, SECOND)]


def test_a_controller_that_leaves_frees_control_without_handing_it_on():
    arbiter, changes = _arbiter()
    arbiter.connected(FIRST)
    arbiter.connected(SECOND)
    arbiter.disconnected(FIRST)
    assert arbiter.controller is None  # the watcher must choose to take it
    assert arbiter.clients() == {SECOND}
    assert arbiter.take(SECOND)
    arbiter.disconnected(SECOND)
    assert arbiter.controller is None
    assert changes == [(None, FIRST), (FIRST, None), (None, SECOND), (SECOND, None)]


def test_a_page_that_is_not_connected_cannot_take_control():
    arbiter, _ = _arbiter()
    assert not arbiter.take(FIRST)
    arbiter.connected(FIRST)
    arbiter.disconnected(FIRST)
    assert not arbiter.take(FIRST)
    assert arbiter.controller is None


def test_a_watcher_leaving_changes_nothing():
    arbiter, changes = _arbiter()
    arbiter.connected(FIRST)
    arbiter.connected(SECOND)
    arbiter.disconnected(SECOND)
    assert arbiter.controller == FIRST
    assert changes == [(None, FIRST)]
