"""SecureTransport: the handshake, sealed round trips, and what it drops (on a simulated clock)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dualtwin.errors import ConfigError, LinkError
from dualtwin.link.keys import generate_key, observer_key
from dualtwin.link.messages import POSE_FRAME_BYTES, PoseFrame, decode, encode
from dualtwin.link.netem import InMemoryNetwork, loopback_pair
from dualtwin.link.secure import SECURE_OVERHEAD_BYTES, LinkRole, SecureConfig, SecureTransport
from dualtwin.runtime.clock import SimulatedClock


def make_pair(*, key=None, config=None, clock=None):
    """An operator (initiator) and a remote (responder) over an in-memory pair, not yet connected."""
    clock = clock or SimulatedClock()
    key = key or generate_key()
    a, b = loopback_pair()
    operator = SecureTransport(a, key, LinkRole.INITIATOR, peer=b.address, clock=clock, config=config)
    remote = SecureTransport(b, key, LinkRole.RESPONDER, clock=clock, config=config)
    return operator, remote, a, b, clock


def connect(operator, remote):
    """Run the handshake: Init, Response, CONFIRM."""
    operator.recv(0)  # sends the Init
    assert remote.recv(0) is None  # answers it
    assert operator.recv(0) is None  # takes the Response, sends the CONFIRM
    assert remote.recv(0) is None  # confirms the session
    assert operator.connected and remote.connected


def test_handshake_then_sealed_messages_round_trip_both_ways():
    operator, remote, a, _, _ = make_pair()
    connect(operator, remote)
    pose = PoseFrame(seq=7, position_m=(0.1, 0.2, 0.3), deadman_held=True)
    operator.send(encode(pose))
    assert decode(remote.recv(0)) == pose
    remote.send(b"robot state")
    assert operator.recv(0) == b"robot state"
    assert remote.peer_address == a.address
    assert (operator.counters.sealed, operator.counters.opened) == (1, 1)
    assert (remote.counters.sealed, remote.counters.opened) == (1, 1)
    assert operator.counters.sealed_bytes == remote.counters.opened_bytes == 46
    assert remote.counters.sealed_bytes == operator.counters.opened_bytes == len(b"robot state") + 13
    assert operator.counters.handshakes_completed == remote.counters.handshakes_completed == 1


def test_sealed_pose_frame_is_46_bytes_of_udp_payload():
    operator, remote, _, b, _ = make_pair()
    connect(operator, remote)
    operator.send(encode(PoseFrame(position_m=(0.0, 0.0, 0.0))))
    sealed, _ = b.recv_from(0)
    assert len(sealed) == POSE_FRAME_BYTES + SECURE_OVERHEAD_BYTES == 46
    assert SecureTransport.overhead_bytes == SECURE_OVERHEAD_BYTES == 13


def test_messages_sent_before_the_session_is_up_are_dropped_and_counted():
    operator, remote, _, _, _ = make_pair()
    operator.send(b"too early")
    remote.send(b"too early too")
    assert operator.counters.dropped_before_session == 1
    assert remote.counters.dropped_before_session == 1
    assert remote.recv(0) is None  # only the Init arrived
    assert remote.counters.opened == 0


def test_an_initiator_needs_a_peer_and_a_responder_the_operator_key():
    a, b = loopback_pair()
    key = generate_key()
    with pytest.raises(ConfigError, match="peer"):
        SecureTransport(a, key, LinkRole.INITIATOR)
    with pytest.raises(ConfigError, match="operator key"):
        SecureTransport(b, observer_key(key), LinkRole.RESPONDER)
    with pytest.raises(ConfigError, match="rekey_after_s"):
        SecureConfig(rekey_after_s=200.0, session_lifetime_s=100.0)


def test_closed_transport_raises_link_error():
    operator, remote, _, _, _ = make_pair()
    operator.close()
    operator.close()
    with pytest.raises(LinkError):
        operator.recv(0)
    with pytest.raises(LinkError):
        operator.send(b"x")


class Tap:
    """An endpoint that records every datagram sent through it (what an eavesdropper on the path sees)."""

    def __init__(self, inner):
        self.inner = inner
        self.sent: list[bytes] = []

    @property
    def address(self):
        return self.inner.address

    def send_to(self, data, address):
        self.sent.append(bytes(data))
        self.inner.send_to(data, address)

    def recv_from(self, timeout_s):
        return self.inner.recv_from(timeout_s)

    def inject(self, data, source):
        self.inner.inject(data, source)

    def close(self):
        self.inner.close()


def make_tapped_pair(*, key=None, config=None, clock=None):
    clock = clock or SimulatedClock()
    key = key or generate_key()
    a, b = loopback_pair()
    ta, tb = Tap(a), Tap(b)
    operator = SecureTransport(ta, key, LinkRole.INITIATOR, peer=b.address, clock=clock, config=config)
    remote = SecureTransport(tb, key, LinkRole.RESPONDER, clock=clock, config=config)
    return operator, remote, ta, tb, clock


def queued(transport) -> int:
    """Datagrams waiting in the in-memory end under transport."""
    inner = transport.inner
    return len(getattr(inner, "inner", inner)._queue)


def drain(transport):
    """Everything transport hands to its caller until its queue is empty (one recv looks at a bounded
    number of dropped datagrams, so a flood takes several)."""
    out = []
    while True:
        data = transport.recv(0)
        if data is not None:
            out.append(data)
        elif not queued(transport):
            return out


def test_the_handshake_retries_every_handshake_retry_s_until_answered():
    clock = SimulatedClock()
    key = generate_key()
    a, b = loopback_pair()
    operator = SecureTransport(a, key, LinkRole.INITIATOR, peer=b.address, clock=clock)
    sent = []
    for t_s in (0.0, 0.1, 0.2, 0.3, 0.5, 0.55):
        clock.set(t_s)
        operator.recv(0)
        sent.append(operator.counters.handshakes_sent)
    assert sent == [1, 1, 1, 2, 2, 3]  # at 0 s, at 0.3 s (due at 0.25 s), at 0.55 s
    # The remote comes up late: the queued Inits are all fresh, it answers each, the newest Response wins.
    remote = SecureTransport(b, key, LinkRole.RESPONDER, clock=clock)
    assert drain(remote) == []
    assert remote.counters.handshakes_sent == 3
    drain(operator)
    drain(remote)
    assert operator.connected and remote.connected
    operator.send(b"hello")
    assert drain(remote) == [b"hello"]


def test_recv_with_a_timeout_waits_on_the_clock_and_resends_the_init():
    clock = SimulatedClock()
    a, b = loopback_pair()
    operator = SecureTransport(a, generate_key(), LinkRole.INITIATOR, peer=b.address, clock=clock)
    assert operator.recv(1.0) is None
    assert clock.now() == 1.0
    assert operator.counters.handshakes_sent == 5  # 0, 0.25, 0.5, 0.75, 1.0


def test_forged_datagrams_are_rejected_and_leave_the_session_working():
    operator, remote, _, b, _ = make_pair()
    connect(operator, remote)
    rng = __import__("random").Random(1)
    for n in range(2000):
        kind_byte = rng.choice([0xA0, 0xA1, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7, 0xAF, 0x31, 0x00])
        b.inject(bytes([kind_byte]) + rng.randbytes(n % 80), b_peer(operator))
    assert drain(remote) == []
    c = remote.counters
    assert c.opened == 0
    assert c.rejected_auth + c.rejected_malformed + c.handshakes_refused + c.handshakes_rate_limited == 2000
    operator.send(b"real")
    assert drain(remote) == [b"real"]


def b_peer(operator):
    """The source address the remote knows the operator by."""
    return operator.inner.address


def test_every_truncation_and_every_bit_flip_of_a_sealed_datagram_is_rejected():
    operator, remote, _, tb, _ = make_tapped_pair()
    connect(operator, remote)
    operator.send(encode(PoseFrame(position_m=(0.1, 0.2, 0.3))))
    sealed, source = tb.recv_from(0)  # taken off the wire before the remote sees it
    for n in range(len(sealed)):
        tb.inject(sealed[:n], source)
    for bit in range(8 * len(sealed)):
        flipped = bytearray(sealed)
        flipped[bit // 8] ^= 1 << (bit % 8)
        tb.inject(bytes(flipped), source)
    assert drain(remote) == []
    c = remote.counters
    assert c.opened == 0
    assert c.rejected_auth + c.rejected_malformed == len(sealed) + 8 * len(sealed)
    tb.inject(sealed, source)  # the original still opens: forgeries never moved the window
    assert [decode(d).position_m for d in drain(remote)] == [PoseFrame(position_m=(0.1, 0.2, 0.3)).position_m]


def test_replayed_datagrams_are_rejected_by_the_window():
    operator, remote, _, tb, _ = make_tapped_pair()
    connect(operator, remote)
    operator.send(b"once")
    sealed, source = tb.recv_from(0)
    tb.inject(sealed, source)
    assert drain(remote) == [b"once"]
    for _ in range(5):
        tb.inject(sealed, source)
    assert drain(remote) == []
    assert remote.counters.rejected_replay == 5


def test_reflected_datagrams_fail_their_tag_both_ways():
    operator, remote, ta, tb, _ = make_tapped_pair()
    connect(operator, remote)
    operator.send(b"from the operator")
    sealed_up, up_source = tb.recv_from(0)
    remote.send(b"from the remote")
    sealed_down, down_source = ta.recv_from(0)
    # The operator's own datagram back to the operator, the remote's back to the remote.
    ta.inject(sealed_up, down_source)
    tb.inject(sealed_down, up_source)
    assert drain(operator) == [] and drain(remote) == []
    assert operator.counters.rejected_auth == 1 and remote.counters.rejected_auth == 1
    # Handshake messages reflected: an Init to the operator, the Response to the remote.
    ta.inject(ta.sent[0], down_source)
    tb.inject(tb.sent[0], up_source)
    assert drain(operator) == [] and drain(remote) == []
    assert operator.counters.rejected_malformed == 1 and remote.counters.rejected_malformed == 1


def test_an_operator_with_another_key_is_refused():
    clock = SimulatedClock()
    a, b = loopback_pair()
    intruder = SecureTransport(a, generate_key(), LinkRole.INITIATOR, peer=b.address, clock=clock)
    remote = SecureTransport(b, generate_key(), LinkRole.RESPONDER, clock=clock)
    for _ in range(8):
        intruder.send(encode(PoseFrame(position_m=(0.5, 0.0, 0.0))))
        drain(remote)
        drain(intruder)
        clock.advance(0.25)
    assert not remote.connected and not intruder.connected
    assert remote.counters.handshakes_refused == 8
    assert remote.counters.handshakes_sent == 0 and remote.counters.opened == 0


def run_session(operator, remote, clock, poses):
    """Connect, then send poses one per 10 ms; return what the remote received."""
    connect(operator, remote)
    got = []
    for i in range(poses):
        operator.send(encode(PoseFrame(seq=i, position_m=(0.001 * i, 0.0, 0.0))))
        got += drain(remote)
        remote.send(b"state %d" % i)
        drain(operator)
        clock.advance(0.01)
    return got


def test_a_captured_session_replayed_into_the_running_remote_moves_nothing():
    operator, remote, ta, tb, clock = make_tapped_pair()
    assert len(run_session(operator, remote, clock, 300)) == 300
    capture = list(ta.sent)  # the operator's whole session as an eavesdropper saw it: Init, CONFIRM, poses
    before = remote.counters
    for datagram in capture:
        tb.inject(datagram, ta.address)
    assert drain(remote) == []
    after = remote.counters
    assert after.opened == before.opened
    assert after.handshakes_refused - before.handshakes_refused == 1  # the Init: not newer than accepted
    assert after.rejected_replay - before.rejected_replay == len(capture) - 1
    assert remote.peer_address == ta.address and remote.connected


def test_a_captured_session_replayed_into_a_new_remote_with_the_same_key_moves_nothing():
    key = generate_key()
    operator, remote, ta, _, clock = make_tapped_pair(key=key)
    assert len(run_session(operator, remote, clock, 300)) == 300
    capture = list(ta.sent)
    _, fresh_end = loopback_pair()
    fresh = SecureTransport(fresh_end, key, LinkRole.RESPONDER, clock=clock)
    for datagram in capture:
        fresh_end.inject(datagram, ta.address)
    assert drain(fresh) == []
    c = fresh.counters
    assert not fresh.connected and c.opened == 0
    # It answers the replayed Init with a nonce of its own, so every captured datagram fails its tag.
    assert c.handshakes_sent == 1 and c.rejected_auth == len(capture) - 1
    clock.advance(SecureConfig().pending_timeout_s)
    fresh.send(b"nobody to send to")
    assert fresh.counters.dropped_before_session == 1 and fresh.peer_address is None


def test_a_stranger_is_dropped_before_any_cryptography_and_audited_at_a_bounded_rate(caplog):
    config = SecureConfig(audit_every_s=1.0)
    operator, remote, _, b, clock = make_pair(config=config)
    connect(operator, remote)
    stranger = ("in-memory", 999_999)
    with caplog.at_level("WARNING", logger="dualtwin.link.secure"):
        for _ in range(100):
            b.inject(b"\xa0" + b"\x00" * 40, stranger)
            clock.advance(0.1)
            drain(remote)
    assert remote.counters.rejected_source == 100
    lines = [r for r in caplog.records if "999999" in r.getMessage()]
    assert len(lines) == 10  # the first drop, then one line a second
    assert "not the session's peer" in lines[0].getMessage()
    assert remote.peer_address == operator.inner.address


def test_audit_memory_stays_bounded_under_a_flood_from_random_sources(caplog):
    config = SecureConfig(max_tracked_sources=64, audit_every_s=1.0)
    operator, remote, _, b, clock = make_pair(config=config)
    connect(operator, remote)
    with caplog.at_level("WARNING", logger="dualtwin.link.secure"):
        for n in range(5000):
            b.inject(b"\xa0" + b"\x00" * 40, ("in-memory", 10_000 + n))
            b.inject(bytes([0xA4]) + b"\x00" * 44, ("in-memory", 20_000 + n))  # an Init
            if n % 100 == 0:
                drain(remote)
                clock.advance(0.01)
    drain(remote)
    assert remote.counters.rejected_source == 5000
    assert len(remote._audit) <= 64 and len(remote._buckets) <= 64
    assert len(caplog.records) < 200


def test_handshakes_are_rate_limited_per_source_before_any_mac_is_computed():
    config = SecureConfig(handshakes_per_s=20.0, handshakes_per_source_per_s=4.0)
    operator, remote, _, b, clock = make_pair(config=config)
    forged_init = bytes([0xA4]) + b"\x00" * 44
    for _ in range(100):
        b.inject(forged_init, ("in-memory", 4242))
    drain(remote)
    c = remote.counters
    assert c.handshakes_refused == 8  # the per-source burst (twice the rate)
    assert c.handshakes_rate_limited == 92
    clock.advance(1.0)
    for _ in range(100):
        b.inject(forged_init, ("in-memory", 4242))
    drain(remote)
    assert remote.counters.handshakes_refused == 8 + 4  # a second's worth of tokens
    connect(operator, remote)  # the operator's own source still gets through


def test_a_plain_datagram_is_counted_and_audited_with_a_hint(caplog):
    operator, remote, _, b, _ = make_pair()
    connect(operator, remote)
    with caplog.at_level("WARNING", logger="dualtwin.link.secure"):
        b.inject(encode(PoseFrame(position_m=(0.0, 0.0, 0.0))), b_peer(operator))
        assert drain(remote) == []
    assert remote.counters.rejected_malformed == 1
    assert "--insecure" in caplog.text


def first_byte_phase(datagram: bytes) -> int:
    return datagram[0] & 1


def test_the_operator_rekeys_after_rekey_after_s_and_the_old_keys_open_only_for_the_grace():
    config = SecureConfig(rekey_after_s=1.0, session_lifetime_s=1.5, rekey_grace_s=0.1)
    operator, remote, ta, tb, clock = make_tapped_pair(config=config)
    connect(operator, remote)
    operator.send(b"phase 0")
    old_sealed, source = tb.recv_from(0)
    assert first_byte_phase(old_sealed) == 0
    operator.send(b"late, phase 0")
    late_sealed, _ = tb.recv_from(0)
    clock.set(1.0)
    operator.send(b"still phase 0")  # the rekey's Init goes out first; this one is sealed on the old keys
    assert drain(remote) == [b"still phase 0"]
    assert operator.counters.handshakes_sent == 2
    drain(operator)  # the Response: new keys, the CONFIRM
    drain(remote)  # confirmed
    assert operator.counters.rekeys == 1 and remote.counters.rekeys == 1
    operator.send(b"phase 1")
    new_sealed, _ = tb.recv_from(0)
    assert first_byte_phase(new_sealed) == 1
    tb.inject(new_sealed, source)
    tb.inject(late_sealed, source)  # in flight across the rekey: the previous keys still open it
    assert drain(remote) == [b"phase 1", b"late, phase 0"]
    remote.send(b"down, phase 1")
    assert first_byte_phase(ta.recv_from(0)[0]) == 1
    clock.advance(0.1)  # the grace is over
    tb.inject(old_sealed, source)
    assert drain(remote) == []
    assert remote.counters.rejected_auth == 1


def test_the_operator_rekeys_after_rekey_after_messages():
    config = SecureConfig(rekey_after_messages=50)
    operator, remote, _, _, clock = make_pair(config=config)
    connect(operator, remote)
    got = []
    for i in range(120):
        operator.send(b"%d" % i)
        got += drain(remote)
        drain(operator)
        clock.advance(0.001)
    assert got == [b"%d" % i for i in range(120)]  # nothing lost across two rekeys
    assert operator.counters.rekeys == remote.counters.rekeys == 2


def test_a_remote_that_restarted_is_found_again_after_handshake_after_silence_s():
    config = SecureConfig(handshake_after_silence_s=0.5)
    key = generate_key()
    operator, remote, a, b, clock = make_pair(key=key, config=config)
    connect(operator, remote)
    remote.send(b"alive")
    assert drain(operator) == [b"alive"]
    # The remote restarts on the same address: a new transport knows no session.
    restarted = SecureTransport(b, key, LinkRole.RESPONDER, clock=clock, config=config)
    operator.send(b"lost")
    assert drain(restarted) == [] and restarted.counters.rejected_source == 1
    clock.advance(0.5)
    operator.send(b"lost too")  # silence for 0.5 s: a new Init goes first
    drain(restarted)
    drain(operator)
    drain(restarted)
    assert restarted.connected
    operator.send(b"found")
    assert drain(restarted) == [b"found"]


def network_of(*roles, key=None, clock=None, config=None):
    """A remote and initiators on one in-memory network; roles: "operator" or "observer" each."""
    clock = clock or SimulatedClock()
    key = key or generate_key()
    net = InMemoryNetwork()
    remote_end = net.endpoint()
    remote = SecureTransport(remote_end, key, LinkRole.RESPONDER, clock=clock, config=config)
    initiators = []
    for role in roles:
        end = net.endpoint()
        own_key = key if role == "operator" else observer_key(key)
        initiators.append(
            SecureTransport(
                end, own_key, LinkRole.INITIATOR, peer=remote_end.address, clock=clock, config=config
            )
        )
    return remote, initiators, clock


def test_an_operator_that_restarted_elsewhere_takes_over_once_it_confirms_and_replies_follow_it():
    remote, (old, new), clock = network_of("operator", "operator")
    connect(old, remote)
    clock.advance(1.0)
    new.recv(0)  # its Init, newer than the old one's
    drain(remote)  # answered, pending: the session and the replies stay with the old operator
    remote.send(b"to the old one")
    assert drain(old) == [b"to the old one"]
    assert remote.peer_address == old.inner.address
    drain(new)  # the Response; the CONFIRM goes out
    drain(remote)  # confirmed: the new operator's session replaces the old one
    assert remote.peer_address == new.inner.address
    remote.send(b"to the new one")
    assert drain(new) == [b"to the new one"] and drain(old) == []
    old.send(b"from the old one")  # its keys are gone with its session
    assert drain(remote) == []
    assert remote.counters.rejected_source == 1
    assert remote.counters.handshakes_completed == 2 and remote.counters.rekeys == 1


def test_an_observer_reads_every_datagram_the_remote_sends_and_can_never_command():
    remote, (operator, observer), clock = network_of("operator", "observer")
    connect(operator, remote)
    observer.recv(0)
    drain(remote)
    drain(observer)
    drain(remote)
    assert observer.connected and remote.observers == 1
    remote.send(b"state 1")
    assert drain(operator) == [b"state 1"] and drain(observer) == [b"state 1"]
    assert remote.counters.observer_copies == 1 and remote.counters.sealed == 1
    # What it sends authenticates as the observer's, and never reaches the remote's caller.
    observer.send(encode(PoseFrame(position_m=(0.3, 0.0, 0.0), deadman_held=True)))
    assert drain(remote) == []
    assert remote.counters.observer_commands_dropped == 1
    # Its datagrams with the operator's source forged fail the operator session's tag.
    remote_end = remote.inner
    observer.send(encode(PoseFrame(position_m=(0.3, 0.0, 0.0), deadman_held=True)))
    sealed, _ = remote_end.recv_from(0)
    remote_end.inject(sealed, operator.inner.address)
    assert drain(remote) == []
    assert remote.counters.rejected_auth == 1 and remote.counters.opened == 0
    # A handshake claiming the operator key's id but MACed with what the observer knows is refused.
    forged = observer.inner
    from dualtwin.link.handshake import Init, encode_init, handshake_key

    init = Init(phase=0, key_id=operator._key.key_id, nonce=b"n" * 16, timestamp_us=1 << 62)
    forged.send_to(encode_init(init, handshake_key(observer._key)), remote_end.address)
    drain(remote)
    assert remote.counters.handshakes_refused == 1
    assert remote.peer_address == operator.inner.address
    operator.send(b"the operator still drives")
    assert drain(remote) == [b"the operator still drives"]


def test_the_remote_serves_at_most_max_observers():
    config = SecureConfig(max_observers=2)
    remote, observers, clock = network_of("observer", "observer", "observer", config=config)
    for observer in observers:
        observer.recv(0)
        drain(remote)
        drain(observer)
        drain(remote)
        clock.advance(0.01)
    assert remote.observers == 2
    remote.send(b"state")
    assert [len(drain(o)) for o in observers] == [0, 1, 1]  # the oldest made room for the newest
    assert remote.counters.dropped_before_session == 1  # no operator yet: only the copies went out


def test_a_hijacker_replaying_the_operator_stream_from_its_own_address_is_dropped_and_replies_stay():
    remote, (operator, hijacker), clock = network_of("operator", "operator")
    remote_end = remote.inner
    tap = []
    connect(operator, remote)
    for i in range(50):
        operator.send(encode(PoseFrame(seq=i, position_m=(0.001 * i, 0.0, 0.0))))
        sealed, source = remote_end.recv_from(0)
        tap.append(sealed)
        remote_end.inject(sealed, source)
        drain(remote)
    for sealed in tap:
        hijacker.inner.send_to(sealed, remote_end.address)
        hijacker.inner.send_to(encode(PoseFrame(position_m=(0.2, 0.0, 0.0))), remote_end.address)
    assert drain(remote) == []
    assert remote.counters.rejected_source == 50 and remote.counters.rejected_malformed == 50
    remote.send(b"state")
    assert drain(operator) == [b"state"]
    assert hijacker.inner.recv_from(0) is None
    assert remote.peer_address == operator.inner.address


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.binary(max_size=120), st.sampled_from(["peer", "stranger"]), st.booleans()), max_size=20
    )
)
def test_arbitrary_datagrams_at_either_end_never_raise_and_never_open(datagrams):
    operator, remote, a, b, _ = make_pair()
    connect(operator, remote)
    for data, who, to_remote in datagrams:
        end, peer = (b, a) if to_remote else (a, b)
        end.inject(
            bytes([0xA0 | (data[0] & 0x0F)]) + data[1:] if data else data,
            peer.address if who == "peer" else ("x", 1),
        )
    assert drain(remote) == [] and drain(operator) == []
    assert remote.counters.opened == operator.counters.opened == 0
    operator.send(b"still works")
    remote.send(b"both ways")
    assert drain(remote) == [b"still works"] and drain(operator) == [b"both ways"]


def test_a_session_that_never_rekeys_expires_at_session_lifetime_s():
    config = SecureConfig(rekey_after_s=1.0, session_lifetime_s=2.0)
    operator, remote, _, _, clock = make_pair(config=config)
    connect(operator, remote)
    clock.advance(2.0)  # the operator never got to rekey (it was not called meanwhile)
    remote.send(b"too late")
    assert not remote.connected and remote.counters.dropped_before_session == 1
    operator.send(b"too late")  # its session expired too: the rekey's Init goes first
    assert operator.counters.dropped_before_session == 1 and not operator.connected
    drain(remote)
    drain(operator)
    drain(remote)
    assert operator.connected and remote.connected


def test_every_transport_is_a_datagram_endpoint_and_the_secure_one_a_transport():
    from dualtwin.link import DatagramEndpoint, NetworkEmulator, Transport, UdpTransport

    a, _ = loopback_pair()
    with UdpTransport() as udp:
        for endpoint in (a, udp, NetworkEmulator(a, clock=SimulatedClock())):
            assert isinstance(endpoint, DatagramEndpoint)
    operator, _, _, _, _ = make_pair()
    assert isinstance(operator, Transport)


def test_the_counters_report_as_json_with_the_contracts_keys():
    operator, remote, _, _, _ = make_pair()
    connect(operator, remote)
    report = remote.counters.to_json()
    for key in (
        "sealed",
        "opened",
        "rejected_auth",
        "rejected_replay",
        "rejected_source",
        "rejected_malformed",
        "handshakes_completed",
        "handshakes_refused",
        "handshakes_rate_limited",
        "rekeys",
        "dropped_before_session",
        "observer_commands_dropped",
    ):
        assert isinstance(report[key], int)
    assert report["handshakes_completed"] == 1


def test_a_flood_of_inits_with_the_operators_address_forged_cannot_starve_its_rekey():
    config = SecureConfig(rekey_after_s=1.0, session_lifetime_s=1.5)
    operator, remote, a, b, clock = make_pair(config=config)
    connect(operator, remote)
    forged_init = bytes([0xA4]) + bytes(44)
    for _ in range(500):
        b.inject(forged_init, a.address)
    drain(remote)
    assert remote.counters.handshakes_rate_limited == 0 and remote.counters.handshakes_refused == 500
    clock.set(1.0)
    operator.send(b"rekey now")
    for _ in range(500):
        b.inject(forged_init, a.address)
    drain(remote)
    drain(operator)
    drain(remote)
    assert operator.counters.rekeys == remote.counters.rekeys == 1
    clock.set(1.6)  # past the first session's lifetime: the second carries on
    operator.send(b"after")
    assert drain(remote) == [b"after"]


def test_one_poll_looks_at_a_bounded_number_of_dropped_datagrams_so_a_flood_cannot_hold_a_loop():
    operator, remote, a, b, _ = make_pair()
    connect(operator, remote)
    for _ in range(1000):
        b.inject(b"\xa0" + bytes(20), ("in-memory", 777))
    operator.send(b"behind the flood")
    assert remote.recv(0) is None
    limit = remote.config.max_drops_per_recv
    assert remote.counters.rejected_source == limit and queued(remote) == 1000 - limit + 1
    assert drain(remote) == [b"behind the flood"]


def test_a_captured_init_replayed_at_any_rate_into_a_restarted_remote_cannot_keep_the_operator_out():
    key = generate_key()
    operator, remote, ta, tb, clock = make_tapped_pair(key=key)
    connect(operator, remote)
    (captured_init,) = [d for d in ta.sent if len(d) == 45]  # the session's Init, off the wire
    # The remote restarts (a fresh responder, as a new process, on the same address); the attacker
    # replays the Init 1000 times with the operator's own address forged, more than any bucket holds.
    restarted = SecureTransport(tb, key, LinkRole.RESPONDER, clock=clock)
    for _ in range(1000):
        tb.inject(captured_init, ta.address)
    assert drain(restarted) == []
    c = restarted.counters
    # The first copy is answered (a fresh remote cannot know it is old: its Response goes nowhere
    # useful); every later copy is refused before the buckets, which stay full for the real operator.
    assert c.handshakes_sent == 1 and c.handshakes_refused == 999 and c.handshakes_rate_limited == 0
    clock.advance(SecureConfig().handshake_after_silence_s)  # the operator hears nothing: it handshakes
    operator.recv(0)
    assert restarted.recv(0) is None
    assert operator.recv(0) is None
    assert restarted.recv(0) is None
    assert restarted.connected and operator.counters.handshakes_completed == 2
    operator.send(b"back")
    assert drain(restarted) == [b"back"]
