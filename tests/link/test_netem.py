"""The network emulator: seeded packet fates (deterministic, no clock), exact delivery times on a simulated
clock, then delivery on real transports (where only what a loaded machine cannot break is asserted:
never earlier than due, in order, all of them).
"""

import statistics
import threading
import time

import pytest

from dualtwin.config import from_dict
from dualtwin.errors import ConfigError, LinkError
from dualtwin.link import (
    ImpairmentModel,
    InMemoryNetwork,
    InMemoryTransport,
    LinkImpairment,
    NetemConfig,
    NetworkEmulator,
    Transport,
    UdpConfig,
    UdpTransport,
    loopback_pair,
)
from dualtwin.runtime.clock import SimulatedClock


def fates(impairment, packets=10000, size=100, interval_s=0.001):
    model = ImpairmentModel(impairment)
    return model, [model.admit(size, i * interval_s) for i in range(packets)]


def lost_pattern(impairment, packets=10000):
    return [len(due) == 0 for due in fates(impairment, packets)[1]]


# --- packet fates (ImpairmentModel) -------------------------------------------------------------------


def test_random_loss_ratio_matches_probability_and_repeats_with_the_seed():
    pattern = lost_pattern(LinkImpairment(loss=0.1, seed=1), packets=20000)
    assert sum(pattern) / len(pattern) == pytest.approx(0.1, abs=0.01)
    assert lost_pattern(LinkImpairment(loss=0.1, seed=1), packets=20000) == pattern
    assert lost_pattern(LinkImpairment(loss=0.1, seed=2), packets=20000) != pattern


def test_loss_pattern_does_not_depend_on_the_other_knobs():
    plain = lost_pattern(LinkImpairment(loss=0.2, seed=3))
    assert lost_pattern(LinkImpairment(loss=0.2, seed=3, duplicate=0.3, jitter_ms=5, delay_ms=10)) == plain


def test_gilbert_elliott_loses_packets_in_bursts_of_mean_length_one_over_p_bad_to_good():
    pattern = lost_pattern(LinkImpairment(burst_p_good_to_bad=0.02, burst_p_bad_to_good=0.25, seed=4), 100000)
    bursts, run = [], 0
    for lost in pattern:
        if lost:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    assert statistics.mean(bursts) == pytest.approx(1 / 0.25, rel=0.15)
    # Stationary loss of the two-state chain: p_gb / (p_gb + p_bg).
    assert sum(pattern) / len(pattern) == pytest.approx(0.02 / 0.27, rel=0.15)
    random_bursts = [1 for i in range(1, len(pattern)) if pattern[i] and pattern[i - 1]]
    assert len(random_bursts) > 0.5 * sum(pattern)  # most losses follow a loss: bursty, not independent


def test_burst_losses_are_counted_apart_from_random_losses():
    model, _ = fates(LinkImpairment(loss=0.05, burst_p_good_to_bad=0.01, burst_p_bad_to_good=0.5, seed=5))
    c = model.counters
    assert c.dropped_burst > 0 and c.dropped_loss > 0
    assert c.dropped == c.dropped_burst + c.dropped_loss
    assert c.offered == 10000


def test_delay_is_constant_without_jitter():
    _, due = fates(LinkImpairment(delay_ms=20), packets=100, interval_s=0.001)
    assert all(d[0] == pytest.approx(i * 0.001 + 0.020) for i, d in enumerate(due))


def test_jitter_does_not_reorder_unless_allowed():
    jitter = {"delay_ms": 20, "jitter_ms": 10, "seed": 6}
    _, due = fates(LinkImpairment(**jitter), packets=2000)
    times = [d[0] for d in due]
    assert times == sorted(times)
    assert max(t - i * 0.001 for i, t in enumerate(times)) <= 0.030 + 1e-9
    _, due = fates(LinkImpairment(**jitter, allow_reorder=True), packets=2000)
    times = [d[0] for d in due]
    assert times != sorted(times)
    assert all(0.010 - 1e-9 <= t - i * 0.001 <= 0.030 + 1e-9 for i, t in enumerate(times))


def test_reorder_holds_packets_back_so_later_ones_overtake():
    model, due = fates(
        LinkImpairment(delay_ms=5, reorder=0.1, reorder_extra_delay_ms=5, seed=7), packets=2000
    )
    times = [d[0] for d in due]
    overtaken = sum(1 for i in range(len(times) - 1) if times[i] > times[i + 1])
    assert model.counters.reordered == pytest.approx(200, rel=0.2)
    assert overtaken > 0.5 * model.counters.reordered


def test_duplicates_arrive_twice_and_are_counted():
    model, due = fates(LinkImpairment(duplicate=0.2, seed=8), packets=5000)
    twice = sum(1 for d in due if len(d) == 2)
    assert twice == model.counters.duplicated
    assert twice / 5000 == pytest.approx(0.2, abs=0.02)


def test_rate_limit_spreads_packets_by_size_over_rate():
    # 1000 bytes at 80 kbit/s take 100 ms on the wire; all offered at once, they leave 100 ms apart.
    model = ImpairmentModel(LinkImpairment(rate_limit_bps=80_000, queue_limit_bytes=10_000))
    due = [model.admit(1000, 0.0)[0] for _ in range(5)]
    assert due == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    overhead = ImpairmentModel(LinkImpairment(rate_limit_bps=80_000, per_packet_overhead_bytes=28))
    assert overhead.admit(972, 0.0)[0] == pytest.approx(0.1)


def test_rate_limited_queue_drops_at_the_tail_when_full():
    model = ImpairmentModel(LinkImpairment(rate_limit_bps=80_000, queue_limit_bytes=3000))
    accepted = [bool(model.admit(1000, 0.0)) for _ in range(10)]
    assert accepted == [True] * 3 + [False] * 7  # one on the wire, two waiting: 3000 bytes
    assert model.counters.dropped_queue == 7
    assert model.admit(1000, 10.0)  # the queue drained


def test_in_flight_bound_drops_at_the_tail():
    model = ImpairmentModel(LinkImpairment(max_in_flight_packets=3))
    assert model.admit(10, 0.0, in_flight=2)
    assert not model.admit(10, 0.0, in_flight=3)
    assert model.counters.dropped_queue == 1


def test_symmetric_config_splits_the_round_trip():
    config = NetemConfig.symmetric(rtt_ms=40, jitter_ms=2, loss=0.01, seed=10)
    assert config.outgoing.delay_ms == config.incoming.delay_ms == 20
    assert (config.outgoing.seed, config.incoming.seed) == (10, 11)
    assert config.incoming.loss == 0.01


def test_config_loads_from_a_nested_table():
    config = from_dict(NetemConfig, {"outgoing": {"delay_ms": 10, "loss": 0.02, "seed": 3}})
    assert config.outgoing == LinkImpairment(delay_ms=10.0, loss=0.02, seed=3)
    assert config.incoming == LinkImpairment()
    with pytest.raises(ConfigError, match="loss"):
        from_dict(NetemConfig, {"incoming": {"loss": 2}})


@pytest.mark.parametrize(
    "values",
    [
        {"delay_ms": -1},
        {"loss": 1.5},
        {"duplicate": -0.1},
        {"rate_limit_bps": 0},
        {"burst_p_good_to_bad": 0.1, "burst_p_bad_to_good": 0},
        {"queue_limit_bytes": 0},
    ],
)
def test_bad_impairment_raises_config_error(values):
    with pytest.raises(ConfigError):
        LinkImpairment(**values)


# --- the in-memory pair -------------------------------------------------------------------------------


def test_loopback_pair_delivers_in_order_both_ways():
    a, b = loopback_pair()
    assert isinstance(a, Transport)
    for i in range(5):
        a.send(bytes([i]))
    assert [b.recv(timeout_s=0) for _ in range(5)] == [bytes([i]) for i in range(5)]
    assert b.recv(timeout_s=0) is None
    b.send(b"back")
    assert a.recv(timeout_s=1) == b"back"


def test_loopback_queue_drops_when_full_and_close_wakes_a_blocked_recv():
    a, b = loopback_pair(max_queued=2)
    for _ in range(3):
        a.send(b"x")
    assert b.datagrams_dropped == 1
    errors = []

    def wait_for_ever():
        try:
            a.recv(timeout_s=None)
        except LinkError as exc:
            errors.append(exc)

    waiter = threading.Thread(target=wait_for_ever)
    waiter.start()
    time.sleep(0.02)
    a.close()
    waiter.join(timeout=2)
    assert not waiter.is_alive() and len(errors) == 1


# --- the emulator on real transports ------------------------------------------------------------------


def drain_when_settled(emulated, receiver, offered):
    """Wait (bounded) until the emulator has decided and delivered every packet, then return them all."""
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        c = emulated.outgoing_counters
        if c.delivered + c.dropped == offered + c.duplicated:
            break
        time.sleep(0.005)
    got = []
    while (data := receiver.recv(timeout_s=0)) is not None:
        got.append(data)
    return got


def one_way_delays_ms(sender, receiver, packets=15, interval_s=0.004):
    """Send numbered packets and return each one's one-way delay in ms, in arrival order."""
    sent_at = {}
    for i in range(packets):
        sent_at[i] = time.monotonic()
        sender.send(i.to_bytes(2, "little"))
        time.sleep(interval_s)
    delays = []
    deadline = time.monotonic() + 2.0
    while len(delays) < packets and time.monotonic() < deadline:
        data = receiver.recv(timeout_s=0.2)
        if data is not None:
            delays.append((time.monotonic() - sent_at[int.from_bytes(data, "little")]) * 1000)
    return delays


@pytest.fixture
def udp_pair():
    server = UdpTransport()
    host, port = server.local_address
    client = UdpTransport(UdpConfig(remote_host=host, remote_port=port))
    yield client, server
    client.close()
    server.close()


def test_outgoing_delay_on_loopback_udp_is_never_shorter_than_configured(udp_pair):
    client, server = udp_pair
    with NetworkEmulator(client, NetemConfig(outgoing=LinkImpairment(delay_ms=25))) as emulated:
        delays = one_way_delays_ms(emulated, server)
        assert len(delays) == 15
        assert min(delays) >= 25 - 0.5  # the OS timer may wake a little early, a loaded machine only late
        assert emulated.outgoing_counters.delivered == 15


def test_incoming_delay_holds_packets_until_due(udp_pair):
    client, server = udp_pair
    with NetworkEmulator(server, NetemConfig(incoming=LinkImpairment(delay_ms=25))) as emulated:
        emulated.recv(timeout_s=0)  # starts the receiver thread
        delays = one_way_delays_ms(client, emulated)
        assert len(delays) == 15
        assert min(delays) >= 25 - 0.5
        # The reply goes to the peer the inner transport learned.
        emulated.send(b"reply")
        assert client.recv(timeout_s=1) == b"reply"


def test_a_round_trip_on_real_threads_takes_at_least_both_delays():
    a, b = loopback_pair()
    config = NetemConfig.symmetric(rtt_ms=30)
    with NetworkEmulator(a, config) as near, NetworkEmulator(b) as far:
        assert min(one_way_delays_ms(near, far, packets=9)) >= 15 - 0.5
        start = time.monotonic()
        near.send(b"ping")
        assert far.recv(timeout_s=5) == b"ping"
        far.send(b"pong")
        assert near.recv(timeout_s=5) == b"pong"
        assert (time.monotonic() - start) * 1000 >= 30 - 1.0


# --- the emulator on a simulated clock: exact ---------------------------------------------------------


def test_on_a_simulated_clock_a_packet_arrives_exactly_at_its_delay():
    clock = SimulatedClock()
    a, b = loopback_pair()
    with NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(delay_ms=25)), clock) as emulated:
        clock.set(1.0)
        emulated.send(b"x")
        clock.set(1.0249)
        emulated.pump()
        assert b.recv(timeout_s=0) is None
        clock.set(1.025)
        emulated.pump()
        assert b.recv(timeout_s=0) == b"x"
        assert emulated.outgoing_counters.delivered == 1


def test_on_a_simulated_clock_a_round_trip_is_exactly_both_one_way_delays():
    clock = SimulatedClock()
    a, b = loopback_pair()
    with NetworkEmulator(a, NetemConfig.symmetric(rtt_ms=30), clock) as near:
        near.send(b"ping")
        clock.set(0.0149)
        near.pump()
        assert b.recv(timeout_s=0) is None
        clock.set(0.015)
        near.pump()
        assert b.recv(timeout_s=0) == b"ping"
        b.send(b"pong")
        near.pump()  # taken in on arrival, now; due 15 ms later
        assert near.recv(timeout_s=0) is None
        assert near.recv(timeout_s=1.0) == b"pong"  # waits on the clock until it is due, no longer
        assert clock.now() == pytest.approx(0.030, abs=1e-12)
        assert near.recv(timeout_s=0.5) is None  # nothing more: it waits out the timeout
        assert clock.now() == pytest.approx(0.530, abs=1e-12)


def test_on_a_simulated_clock_the_rate_limit_spaces_arrivals_exactly():
    # 5 × 500 bytes at 200 kbit/s: 20 ms each on the wire.
    clock = SimulatedClock()
    a, b = loopback_pair()
    with NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(rate_limit_bps=200_000)), clock) as emulated:
        for _ in range(5):
            emulated.send(bytes(500))
        arrivals = []
        for step_ms in range(1, 121):
            clock.set(step_ms / 1000)
            emulated.pump()
            while b.recv(timeout_s=0) is not None:
                arrivals.append(clock.now())
    assert arrivals == pytest.approx([0.020, 0.040, 0.060, 0.080, 0.100], abs=1e-12)


def test_on_a_simulated_clock_outages_count_from_the_emulators_start_on_its_clock():
    clock = SimulatedClock(5.0)
    a, b = loopback_pair()
    config = NetemConfig(outgoing=LinkImpairment(outages_s=((1.0, 2.0),)))
    with NetworkEmulator(a, config, clock) as emulated:
        delivered = []
        for k in range(30):  # 0.0 … 2.9 s after the emulator was made
            clock.set(5.0 + k / 10)
            emulated.send(bytes([k]))
            delivered += [data[0] for data in iter(lambda: b.recv(timeout_s=0), None)]
        assert delivered == list(range(10)) + list(range(20, 30))
        assert emulated.outgoing_counters.dropped_outage == 10


def test_on_a_simulated_clock_nothing_runs_in_the_background():
    clock = SimulatedClock()
    a, _ = loopback_pair()
    with NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(delay_ms=10)), clock) as emulated:
        assert emulated._sender is None
        emulated.recv(timeout_s=0)
        assert emulated._receiver is None


def test_seeded_loss_delivers_the_same_packets_every_run():
    def delivered(seed):
        a, b = loopback_pair()
        with NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(loss=0.3, seed=seed))) as emulated:
            for i in range(200):
                emulated.send(i.to_bytes(2, "little"))
            got = [int.from_bytes(data, "little") for data in drain_when_settled(emulated, b, 200)]
            counters = emulated.outgoing_counters
        assert counters.delivered == len(got) == 200 - counters.dropped_loss
        return got

    first = delivered(seed=12)
    assert first == sorted(first) and 100 < len(first) < 180
    assert delivered(seed=12) == first
    assert delivered(seed=13) != first


def test_duplicates_are_delivered_twice():
    a, b = loopback_pair()
    with NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(duplicate=0.25, seed=14))) as emulated:
        for i in range(100):
            emulated.send(bytes([i]))
        got = [data[0] for data in drain_when_settled(emulated, b, 100)]
        counters = emulated.outgoing_counters
    assert len(got) == 100 + counters.duplicated == counters.delivered
    assert 10 < counters.duplicated < 45
    assert sorted(set(got)) == list(range(100))


def test_rate_limit_spreads_real_deliveries():
    # 5 × 500 bytes at 200 kbit/s: 20 ms each, so the last arrives at least 100 ms after the burst is sent.
    a, b = loopback_pair()
    with NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(rate_limit_bps=200_000))) as emulated:
        start = time.monotonic()
        for _ in range(5):
            emulated.send(bytes(500))
        arrivals = []
        for _ in range(5):
            assert b.recv(timeout_s=5) is not None
            arrivals.append(time.monotonic() - start)
    assert arrivals[0] >= 0.018
    assert arrivals[-1] >= 0.095
    assert arrivals == sorted(arrivals)


def test_close_stops_the_threads_and_closes_the_inner_transport():
    a, _ = loopback_pair()
    emulated = NetworkEmulator(a, NetemConfig(outgoing=LinkImpairment(delay_ms=1000)))
    emulated.send(b"never delivered")
    emulated.recv(timeout_s=0)
    emulated.close()
    emulated.close()
    assert not emulated._sender.is_alive() and not emulated._receiver.is_alive()
    with pytest.raises(LinkError):
        a.send(b"x")
    with pytest.raises(LinkError):
        emulated.send(b"x")
    with pytest.raises(LinkError):
        emulated.recv(timeout_s=0)


def test_a_background_send_failure_is_raised_by_the_next_send():
    lonely = InMemoryTransport()  # no peer: every inner send fails
    with NetworkEmulator(lonely) as emulated:
        emulated.send(b"lost")
        deadline = time.monotonic() + 1
        while emulated.outgoing_counters.errors == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        with pytest.raises(LinkError, match="no peer"):
            emulated.send(b"next")


def test_scheduled_outage_drops_everything_inside_its_window_only():
    model = ImpairmentModel(LinkImpairment(outages_s=((1.0, 2.0),)), origin_s=100.0)
    fates = [bool(model.admit(30, 100.0 + t / 10)) for t in range(30)]  # 0.0 … 2.9 s after the origin
    assert fates == [True] * 10 + [False] * 10 + [True] * 10
    assert model.counters.dropped_outage == 10 and model.counters.dropped == 10
    with pytest.raises(ConfigError, match="outages_s"):
        LinkImpairment(outages_s=((2.0, 1.0),))


def test_the_emulator_keeps_each_datagrams_source_and_destination_through_its_delay_queue():
    clock = SimulatedClock()
    net = InMemoryNetwork()
    here, there, elsewhere = net.endpoint(), net.endpoint(), net.endpoint()
    config = NetemConfig(outgoing=LinkImpairment(delay_ms=10.0), incoming=LinkImpairment(delay_ms=5.0))
    emulator = NetworkEmulator(here, config, clock)
    emulator.send_to(b"to there", there.address)
    emulator.send_to(b"to elsewhere", elsewhere.address)
    assert there.recv_from(0) is None
    clock.advance(0.01)
    emulator.pump()
    assert there.recv_from(0) == (b"to there", here.address)
    assert elsewhere.recv_from(0) == (b"to elsewhere", here.address)
    there.send_to(b"from there", here.address)
    elsewhere.send_to(b"from elsewhere", here.address)
    assert emulator.recv_from(1.0) == (b"from there", there.address)
    assert clock.now() == pytest.approx(0.015)
    assert emulator.recv(0) == b"from elsewhere"


def test_an_in_memory_end_routes_send_to_only_to_its_peer_and_injects_a_forged_source():
    a, b = loopback_pair()
    a.send_to(b"to b", b.address)
    a.send_to(b"to nowhere", ("in-memory", -1))
    assert b.recv_from(0) == (b"to b", a.address)
    assert b.recv_from(0) is None
    assert a.datagrams_unroutable == 1
    b.inject(b"forged", ("10.0.0.1", 5000))
    assert b.recv_from(0) == (b"forged", ("10.0.0.1", 5000))
    a.send(b"plain")
    assert b.recv(0) == b"plain"
