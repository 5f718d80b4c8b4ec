"""SecureTransport on real UDP sockets (127.0.0.1) and through the NetworkEmulator."""

from __future__ import annotations

import pytest

from dualtwin.link import (
    InMemoryNetwork,
    LinkImpairment,
    NetemConfig,
    NetworkEmulator,
    UdpConfig,
    UdpTransport,
)
from dualtwin.link.keys import generate_key
from dualtwin.link.messages import PoseFrame, decode, encode
from dualtwin.link.secure import LinkRole, SecureTransport
from dualtwin.runtime.clock import SimulatedClock


def receive(transport, tries=200):
    """The next message, waiting a little at a time (real sockets: no assumption on how long)."""
    for _ in range(tries):
        data = transport.recv(0.05)
        if data is not None:
            return data
    return None


def handshake_over(operator, remote, tries=200):
    for _ in range(tries):
        operator.recv(0.01)
        remote.recv(0.01)
        if operator.connected and remote.connected:
            return
    raise AssertionError(f"no session: {operator.counters} {remote.counters}")


@pytest.fixture
def udp_link():
    key = generate_key()
    remote_socket = UdpTransport(UdpConfig(learn_peer=False))
    operator_socket = UdpTransport(UdpConfig(learn_peer=False))
    remote = SecureTransport(remote_socket, key, LinkRole.RESPONDER)
    operator = SecureTransport(operator_socket, key, LinkRole.INITIATOR, peer=remote_socket.local_address)
    yield operator, remote, operator_socket, remote_socket
    operator.close()
    remote.close()


def test_a_session_over_real_udp_carries_sealed_messages_both_ways(udp_link):
    operator, remote, operator_socket, remote_socket = udp_link
    handshake_over(operator, remote)
    pose = PoseFrame(seq=1, position_m=(0.1, -0.2, 0.3), deadman_held=True)
    before = remote_socket.counters
    operator.send(encode(pose))
    assert decode(receive(remote)) == pose
    after = remote_socket.counters
    assert (
        after.datagrams_received - before.datagrams_received,
        after.bytes_received - before.bytes_received,
    ) == (
        1,
        46,
    )
    remote.send(b"robot state")
    assert receive(operator) == b"robot state"
    assert remote.peer_address[:2] == operator_socket.local_address
    assert remote.local_address == remote_socket.local_address
    assert operator.handshake_timing is not None and operator.handshake_timing.rtt_us >= 0


def test_a_hijacker_on_a_second_socket_is_dropped_and_the_replies_never_switch(udp_link):
    operator, remote, operator_socket, remote_socket = udp_link
    handshake_over(operator, remote)
    hijacker = UdpTransport(UdpConfig())
    try:
        # A valid-looking stream: plain poses, and the operator's own sealed poses replayed from elsewhere.
        for i in range(20):
            operator.send(encode(PoseFrame(seq=i, position_m=(0.001 * i, 0.0, 0.0), deadman_held=True)))
            assert receive(remote) is not None
        # Datagrams the operator's session really sealed (as if captured before they arrived), but sent
        # from the hijacker's socket.
        session = operator._session
        sealed = [session.seal(encode(PoseFrame(seq=i, position_m=(0.2, 0.0, 0.0)))) for i in range(20, 40)]
        for datagram in sealed:
            hijacker.send_to(datagram, remote_socket.local_address)
            hijacker.send_to(
                encode(PoseFrame(seq=0x7FFF_FFFF, position_m=(0.2, 0, 0))), remote_socket.local_address
            )
        remote.send(b"state after the attack")
        assert receive(operator) == b"state after the attack"
        assert remote.recv(0.2) is None
        counters = remote.counters
        assert counters.rejected_source == 20 and counters.rejected_malformed == 20
        assert counters.opened == 20
        assert hijacker.recv(0.05) is None  # nothing ever went to the hijacker
        assert remote.peer_address[:2] == operator_socket.local_address
    finally:
        hijacker.close()


def test_over_the_emulator_on_a_simulated_clock_the_session_is_up_after_one_round_trip():
    clock = SimulatedClock()
    net = InMemoryNetwork()
    operator_end, remote_end = net.endpoint(), net.endpoint()
    delay = NetemConfig(outgoing=LinkImpairment(delay_ms=20.0))
    operator_link = NetworkEmulator(operator_end, delay, clock)
    remote_link = NetworkEmulator(remote_end, delay, clock)
    key = generate_key()
    operator = SecureTransport(operator_link, key, LinkRole.INITIATOR, peer=remote_end.address, clock=clock)
    remote = SecureTransport(remote_link, key, LinkRole.RESPONDER, clock=clock)
    operator.send(b"too early")  # the Init leaves at 0 ms, due at the remote at 20 ms
    clock.set(0.02)
    operator_link.pump()
    assert remote.recv(0) is None  # answered at once: the Response is due at the operator at 40 ms
    clock.set(0.04)
    remote_link.pump()
    assert operator.recv(0) is None  # the session is up; the CONFIRM leaves
    assert operator.connected and not remote.connected
    timing = operator.handshake_timing
    assert (timing.rtt_us, timing.offset_us) == (40_000, 0)
    assert (timing.t2_us - timing.t1_us, timing.t4_us - timing.t3_us) == (20_000, 20_000)
    operator.send(b"pose")
    clock.set(0.06)
    operator_link.pump()
    assert remote.recv(0) == b"pose"  # the CONFIRM made the session, then the pose opened
    assert remote.connected
    assert operator.counters.handshakes_sent == 1 and operator.counters.dropped_before_session == 1
