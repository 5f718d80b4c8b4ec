"""SecureTransport: the handshake, sealed round trips, and what it drops (on a simulated clock)."""

from __future__ import annotations

import pytest

from dualtwin.errors import ConfigError, LinkError
from dualtwin.link.keys import generate_key, observer_key
from dualtwin.link.messages import POSE_FRAME_BYTES, PoseFrame, decode, encode
from dualtwin.link.netem import loopback_pair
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
