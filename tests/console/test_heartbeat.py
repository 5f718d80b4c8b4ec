"""The page heartbeat on a simulated clock: the stamp advances only while the controlling page answers
in time, so the virtual stylus's deadman releases heartbeat_timeout_s after the page stops answering."""

import threading

import pytest

from dualtwin.console.arbitration import ControlArbiter
from dualtwin.console.controls import ConsoleControls
from dualtwin.console.heartbeat import NO_PAGE_WALL_S, PageHeartbeat, ping_loop
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.haptics.console_stylus import ConsoleStylus, ConsoleStylusConfig
from dualtwin.runtime.clock import SimulatedClock

PAGE, OTHER = 3, 4
TIMEOUT_S = 0.5


@pytest.fixture
def clock():
    return SimulatedClock(start_s=100.0)


def test_no_controlling_page_means_stamp_zero(clock):
    heartbeat = PageHeartbeat(TIMEOUT_S, clock)
    assert heartbeat.heartbeat_wall_s == NO_PAGE_WALL_S
    assert not heartbeat.alive()
    heartbeat.controller_changed(PAGE)
    assert heartbeat.heartbeat_wall_s == clock.wall_time()
    heartbeat.controller_changed(None)
    assert heartbeat.heartbeat_wall_s == NO_PAGE_WALL_S


def test_an_answer_in_time_advances_the_stamp(clock):
    heartbeat = PageHeartbeat(TIMEOUT_S, clock)
    heartbeat.controller_changed(PAGE)
    sent = heartbeat.ping_sent(PAGE)
    clock.advance(0.2)
    assert heartbeat.answered(PAGE, sent)
    assert heartbeat.heartbeat_wall_s == clock.wall_time()
    assert heartbeat.alive()


def test_a_late_answer_does_not_advance_it(clock):
    heartbeat = PageHeartbeat(TIMEOUT_S, clock)
    heartbeat.controller_changed(PAGE)
    stamp = heartbeat.heartbeat_wall_s
    sent = heartbeat.ping_sent(PAGE)
    clock.advance(TIMEOUT_S + 0.01)
    assert not heartbeat.answered(PAGE, sent)
    assert heartbeat.heartbeat_wall_s == stamp
    assert heartbeat.late_answers == 1
    assert not heartbeat.alive()


def test_only_the_controlling_page_counts(clock):
    heartbeat = PageHeartbeat(TIMEOUT_S, clock)
    heartbeat.controller_changed(PAGE)
    stamp = heartbeat.heartbeat_wall_s
    clock.advance(0.1)
    assert not heartbeat.answered(OTHER, heartbeat.ping_sent(OTHER))
    assert heartbeat.heartbeat_wall_s == stamp


def test_a_silent_page_releases_the_stylus_deadman_after_the_timeout(clock):
    """Controls publish the stamp; the page answers for a while, then stops: the stamp stops advancing,
    and the stylus record's stamp ages past the timeout on the reader's clock."""
    with ConsoleInputChannel.create() as channel:
        heartbeat = PageHeartbeat(TIMEOUT_S, clock)
        holder = {}
        arbiter = ControlArbiter(on_change=lambda old, new: holder["c"].controller_changed(old, new))
        controls = ConsoleControls(channel, arbiter, heartbeat, clock, device_console=True)
        holder["c"] = controls
        arbiter.connected(PAGE)
        controls.set_deadman(PAGE, True)
        for _ in range(5):  # answering every 0.1 s
            sent = heartbeat.ping_sent(PAGE)
            clock.advance(0.1)
            heartbeat.answered(PAGE, sent)
            controls.tick()
            sample = channel.read_stylus()
            assert sample.deadman_held
            assert clock.wall_time() - sample.heartbeat_wall_s <= TIMEOUT_S
        last = channel.read_stylus().heartbeat_wall_s
        for _ in range(6):  # silent: pings go out, no answer comes
            heartbeat.ping_sent(PAGE)
            clock.advance(0.1)
            controls.tick()
        sample = channel.read_stylus()
        assert sample.heartbeat_wall_s == last == channel.read_commands().heartbeat_wall_s
        assert clock.wall_time() - sample.heartbeat_wall_s > TIMEOUT_S
        with ConsoleStylus(
            ConsoleStylusConfig(channel_name=channel.name, heartbeat_timeout_s=TIMEOUT_S), clock=clock
        ) as stylus:
            assert not stylus.read().deadman_held


def test_ping_loop_pings_the_controller_until_stopped():
    clock = SimulatedClock()
    heartbeat = PageHeartbeat(TIMEOUT_S, clock)
    heartbeat.controller_changed(PAGE)
    stop = threading.Event()
    pinged = []

    lock = threading.Lock()

    def ping(client_id: int, timeout_s: float) -> bool:
        with lock:
            pinged.append((client_id, timeout_s))
            clock.advance(0.05)
            if len(pinged) == 3:
                stop.set()
        return True

    ping_loop(heartbeat, lambda: PAGE, ping, stop, period_s=0.0)  # returns when its pings are done
    assert pinged[:3] == [(PAGE, TIMEOUT_S)] * 3
    assert heartbeat.answers == len(pinged) >= 3  # every ping the page saw was answered in time
    assert heartbeat.pings >= heartbeat.answers  # (one submitted as it stopped may be cancelled)
    assert heartbeat.heartbeat_wall_s <= clock.wall_time()


def test_ping_loop_overlaps_pings_to_a_slow_page():
    """While one ping waits for a slow page's answer, the next goes out: several are in flight."""
    clock = SimulatedClock()
    heartbeat = PageHeartbeat(TIMEOUT_S, clock)
    heartbeat.controller_changed(PAGE)
    stop, answer = threading.Event(), threading.Event()
    in_flight, most = [0], [0]
    lock = threading.Lock()

    def ping(client_id: int, timeout_s: float) -> bool:
        with lock:
            in_flight[0] += 1
            most[0] = max(most[0], in_flight[0])
            if in_flight[0] >= 2:
                answer.set()  # the page answers once a second ping is out
                stop.set()
        answer.wait(30.0)
        with lock:
            in_flight[0] -= 1
        return True

    guard = threading.Timer(30.0, stop.set)  # a loop that never overlaps fails instead of hanging
    guard.start()
    ping_loop(heartbeat, lambda: PAGE, ping, stop, period_s=0.01)
    guard.cancel()
    assert most[0] >= 2
    assert heartbeat.answers >= 2
