"""ZenohTransport on loopback, in peer mode with multicast scouting off: datagrams both ways, the secure
layer on top, a read-only observer, a router between the ends."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest

from dualtwin.errors import ConfigError, LinkError
from dualtwin.link.keys import generate_key, observer_key
from dualtwin.link.messages import PoseFrame, RobotState, decode, encode
from dualtwin.link.secure import LinkRole, SecureTransport
from dualtwin.link.zenoh_transport import (
    REMOTE_ADDRESS,
    ZenohConfig,
    ZenohEnd,
    ZenohTransport,
    parse_endpoint,
    zenoh_config,
)

if os.environ.get("DUALTWIN_REQUIRE_ZENOH"):  # .ci/run installs the extra: there these must run
    import zenoh
else:
    zenoh = pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed: pip install dualtwin[zenoh]")


DELIVERY_TIMEOUT_S = 60.0  # an upper bound for a loaded machine


def free_endpoint() -> str:
    """A tcp endpoint on 127.0.0.1 with a port free now (port 0 would be picked the same way)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


def receive(transport, tries=200):
    """The next datagram, waiting a little at a time (a real link: no assumption on how long)."""
    for _ in range(tries):
        got = transport.recv_from(0.05) if hasattr(transport, "recv_from") else transport.recv(0.05)
        if got is not None:
            return got
    return None


def until_received(sender, receiver, data: bytes, tries=100):
    """Send data until the receiver gets a datagram (the subscriber's declaration travels first);
    return what it got and its source."""
    for _ in range(tries):
        sender.send(data)
        got = receiver.recv_from(0.05)
        if got is not None:
            return got
    raise AssertionError(f"nothing arrived: {sender.counters} {receiver.counters}")


def drain(transport):
    while transport.recv_from(0.02) is not None:
        pass


@pytest.fixture
def endpoint():
    return free_endpoint()


@pytest.fixture
def plain_link(endpoint):
    remote = ZenohTransport(ZenohConfig.remote(endpoint, session_name="t1"))
    operator = ZenohTransport(ZenohConfig.operator(endpoint, session_name="t1"))
    yield operator, remote
    operator.close()
    remote.close()


def test_the_native_config_is_peer_mode_on_the_given_endpoints_with_scouting_off(endpoint):
    native = zenoh_config(ZenohConfig.remote(endpoint), (endpoint,))
    assert json.loads(native.get_json("mode")) == "peer"
    assert json.loads(native.get_json("listen/endpoints")) == [endpoint]
    assert json.loads(native.get_json("connect/endpoints")) == []
    assert json.loads(native.get_json("scouting/multicast/enabled")) is False
    assert json.loads(native.get_json("scouting/gossip/enabled")) is False
    assert json.loads(native.get_json("transport/link/rx/max_message_size")) == 1 << 16  # not 1 GiB
    operator = zenoh_config(ZenohConfig.operator(endpoint), ())
    # A Zenoh peer listens on every interface unless told: the operator end is told nothing.
    assert json.loads(operator.get_json("listen/endpoints")) == []
    assert json.loads(operator.get_json("connect/endpoints")) == [endpoint]


def test_datagrams_go_both_ways_and_the_remote_learns_the_sender(plain_link):
    operator, remote = plain_link
    data, source = until_received(operator, remote, b"pose 1")
    assert data == b"pose 1"
    assert source == ("zenoh", operator.id) == operator.local_address
    drain(remote)
    assert remote.peer_address == source
    remote.send(b"robot state")
    assert receive(operator) == (b"robot state", REMOTE_ADDRESS)
    assert remote.counters.datagrams_sent == 1 and operator.counters.datagrams_received == 1
    # What the remote sends to one sender goes on that sender's own key: no one else receives it.
    remote.send_to(b"to a stranger", ("zenoh", "0123abcd"))
    assert operator.recv_from(0.2) is None


def test_a_received_datagram_over_the_limit_is_dropped_and_counted(endpoint):
    remote = ZenohTransport(ZenohConfig.remote(endpoint, session_name="t6"))
    sender = zenoh.open(zenoh_config(ZenohConfig.operator(endpoint), ()))
    try:
        publisher = sender.declare_publisher("dualtwin/t6/to_remote/0123abcd")
        junk = sender.declare_publisher("dualtwin/t6/to_remote/not-an-id")
        for _ in range(50):
            publisher.put(b"x" * 2000)  # above max_datagram_bytes (1472)
            junk.put(b"from a key with no sender id")
            publisher.put(b"fits")
            if remote.recv_from(0.05) is not None:
                break
        counters = remote.counters
        assert counters.datagrams_oversize >= 1 and counters.datagrams_ignored >= 1
        assert counters.datagrams_received >= 1
    finally:
        sender.close()
        remote.close()


def test_oversize_and_closed_use_are_link_errors(plain_link, endpoint):
    operator, remote = plain_link
    with pytest.raises(LinkError, match="exceeds max_datagram_bytes"):
        operator.send(b"x" * 1473)
    with pytest.raises(LinkError, match="no operator has sent"):
        remote.send(b"nobody yet")
    with pytest.raises(LinkError, match="no route"):
        operator.send_to(b"x", ("zenoh", "0123abcd"))
    operator.close()
    operator.close()
    with pytest.raises(LinkError, match="closed"):
        operator.send(b"x")
    with pytest.raises(LinkError, match="closed"):
        operator.recv(0.0)


def test_a_remote_on_a_taken_endpoint_says_what_to_do(plain_link, endpoint):
    with pytest.raises(LinkError, match="another --zenoh-endpoint"):
        ZenohTransport(ZenohConfig.remote(endpoint, session_name="t1"))


def test_a_listening_port_0_is_a_free_one_picked_at_open():
    remote = ZenohTransport(ZenohConfig.remote("tcp/127.0.0.1:0", session_name="t2"))
    try:
        protocol, host, port = parse_endpoint(remote.endpoint)
        assert (protocol, host) == ("tcp", "127.0.0.1") and port > 0
        operator = ZenohTransport(ZenohConfig.operator(remote.endpoint, session_name="t2"))
        with operator:
            assert until_received(operator, remote, b"hello")[0] == b"hello"
    finally:
        remote.close()


def test_another_session_name_on_the_same_endpoint_hears_nothing(endpoint):
    remote = ZenohTransport(ZenohConfig.remote(endpoint, session_name="lab-a"))
    ours = ZenohTransport(ZenohConfig.operator(endpoint, session_name="lab-a"))
    theirs = ZenohTransport(ZenohConfig.operator(endpoint, session_name="lab-b"))
    try:
        until_received(ours, remote, b"ours")
        drain(remote)
        for _ in range(20):
            theirs.send(b"theirs")
        assert remote.recv_from(0.3) is None
    finally:
        for transport in (theirs, ours, remote):
            transport.close()


def test_bad_configs_are_refused_with_the_form_to_use():
    with pytest.raises(ConfigError, match="PROTO/HOST:PORT"):
        ZenohConfig.remote("127.0.0.1:7447")
    with pytest.raises(ConfigError, match="PROTO/HOST:PORT"):
        ZenohConfig.operator("tcp/127.0.0.1:0")
    with pytest.raises(ConfigError, match="session name"):
        ZenohConfig.remote(session_name="a/b")
    with pytest.raises(ConfigError, match="give connect"):
        ZenohConfig(end=ZenohEnd.OPERATOR)
    with pytest.raises(ConfigError, match="router"):
        ZenohConfig(end=ZenohEnd.REMOTE, mode="client", listen=("tcp/127.0.0.1:7447",))


def handshake_over(initiators, remote, tries=300):
    for _ in range(tries):
        for initiator in initiators:
            initiator.recv(0.005)
        remote.recv(0.005)
        if (
            all(i.connected for i in initiators)
            and remote.connected
            and remote.observers == len(initiators) - 1
        ):
            return
    raise AssertionError(f"no sessions: {[i.counters for i in initiators]} {remote.counters}")


def robot_state(seq: int) -> RobotState:
    return RobotState(seq=seq, joint_positions_rad=(0.125 * seq, -1.5, 1.5, -1.5, -1.5, 0.0))


def test_the_secure_layer_seals_the_same_datagrams_over_zenoh(endpoint):
    key = generate_key()
    remote_end = ZenohTransport(ZenohConfig.remote(endpoint, session_name="t3"))
    operator_end = ZenohTransport(ZenohConfig.operator(endpoint, session_name="t3"))
    remote = SecureTransport(remote_end, key, LinkRole.RESPONDER)
    operator = SecureTransport(operator_end, key, LinkRole.INITIATOR, peer=REMOTE_ADDRESS)
    try:
        handshake_over([operator], remote)
        pose = PoseFrame(seq=1, position_m=(0.1, -0.2, 0.3), deadman_held=True)
        before = remote_end.counters.bytes_received
        operator.send(encode(pose))
        assert decode(receive(remote)) == pose
        assert remote_end.counters.bytes_received - before == 46  # the sealed PoseFrame, as on UDP
        remote.send(encode(robot_state(1)))
        assert decode(receive(operator)) == robot_state(1)
        assert remote.peer_address == operator_end.local_address
    finally:
        operator.close()
        remote.close()


def test_an_observer_reads_the_stream_undisturbed_and_commands_nothing(endpoint):
    key = generate_key()
    remote_end = ZenohTransport(ZenohConfig.remote(endpoint, session_name="t4"))
    remote = SecureTransport(remote_end, key, LinkRole.RESPONDER)
    operator = SecureTransport(
        ZenohTransport(ZenohConfig.operator(endpoint, session_name="t4")),
        key,
        LinkRole.INITIATOR,
        peer=REMOTE_ADDRESS,
    )
    observer_end = ZenohTransport(ZenohConfig.operator(endpoint, session_name="t4"))
    observer = SecureTransport(observer_end, observer_key(key), LinkRole.INITIATOR, peer=REMOTE_ADDRESS)
    # A plain Zenoh subscriber on the whole session, a peer of the remote: it sees what the remote
    # publishes (a peer relays no one else's publications), sealed, and sends nothing.
    raw_session = zenoh.open(zenoh_config(ZenohConfig.operator(endpoint), ()))
    raw: list[bytes] = []
    raw_session.declare_subscriber("dualtwin/t4/**", lambda sample: raw.append(sample.payload.to_bytes()))
    try:
        handshake_over([operator, observer], remote)
        established = remote.counters
        # One pose, the observer's stray and one state at a time, each taken in before the next, as the
        # link's rates pace them: our publications are congestion control DROP, and 60 sent at once filled
        # a loaded machine's queue (the remote missed pose 19 of 20 in a fresh-clone run at load ~4).
        poses, seen_by = [], {"operator": [], "observer": []}
        for seq in range(1, 21):
            operator.send(encode(PoseFrame(seq=seq, position_m=(0.001 * seq, 0.0, 0.1), deadman_held=True)))
            # The observer tries to command: a pose of its own, sealed under its session.
            observer.send(encode(PoseFrame(seq=1000 + seq, position_m=(0.5, 0.5, 0.5), deadman_held=True)))
            poses.append(decode(receive(remote)).seq)
            remote.send(encode(robot_state(seq)))
            for name, side in (("operator", operator), ("observer", observer)):
                seen_by[name].append(decode(receive(side)).seq)
        poses += [decode(m).seq for m in iter(lambda: receive(remote, tries=10), None)]
        assert poses == list(range(1, 21))  # the operator's, all of them; none of the observer's
        counters = remote.counters
        assert counters.observer_commands_dropped == 20
        assert counters.rekeys == established.rekeys and remote.connected  # the operator's session stayed
        assert remote.peer_address == operator.inner.local_address
        for name, side in (("operator", operator), ("observer", observer)):
            seen_by[name] += [decode(m).seq for m in iter(lambda side=side: receive(side, tries=10), None)]
        assert seen_by["operator"] == seen_by["observer"] == list(range(1, 21))
        assert observer.counters.opened == 20 and counters.observer_copies >= 20
        # The raw subscriber saw the remote's sealed datagrams only: none decodes as a plain message.
        # Its session's samples come on Zenoh's threads: wait for them. Our publications are congestion
        # control DROP (a late pose is worth nothing), so on a loaded machine a subscriber that is no
        # party to the link may miss some (38 of the 40 came at load 4-10, twice): it must have seen
        # most of the stream, and every one it saw must be sealed.
        deadline = time.monotonic() + DELIVERY_TIMEOUT_S
        while len(raw) < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(raw) >= 20
        for data in raw:
            with pytest.raises(LinkError):
                decode(data)
    finally:
        raw_session.close()
        for side in (observer, operator, remote):
            side.close()


def test_both_ends_reach_each_other_through_a_router(endpoint):
    router_config = zenoh.Config()
    router_config.insert_json5("mode", '"router"')
    router_config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router_config.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(router_config)
    try:
        remote = ZenohTransport(ZenohConfig.remote(endpoint, session_name="t5", router=True))
        operator = ZenohTransport(ZenohConfig.operator(endpoint, session_name="t5", router=True))
        with remote, operator:
            data, source = until_received(operator, remote, b"via the router")
            assert (data, source) == (b"via the router", operator.local_address)
            drain(remote)
            remote.send(b"back")
            assert receive(operator) == (b"back", REMOTE_ADDRESS)
    finally:
        router.close()


def test_a_client_with_no_router_there_says_what_to_do(endpoint):
    with pytest.raises(LinkError, match="zenohd"):
        ZenohTransport(ZenohConfig.operator(endpoint, router=True))


def test_the_network_emulator_impairs_a_zenoh_link_as_it_does_udp(endpoint):
    from dualtwin.link.netem import LinkImpairment, NetemConfig, NetworkEmulator

    remote = ZenohTransport(ZenohConfig.remote(endpoint, session_name="t7"))
    # About half the packets lost on the way out (a seeded draw), the rest 5 ms late.
    lossy = NetemConfig(outgoing=LinkImpairment(delay_ms=5.0, loss=0.5, seed=1))
    operator = NetworkEmulator(ZenohTransport(ZenohConfig.operator(endpoint, session_name="t7")), lossy)
    try:
        until_received(operator.inner, remote, b"path up")  # straight through the inner end first
        drain(remote)
        for seq in range(200):
            operator.send_to(f"pose {seq}".encode(), REMOTE_ADDRESS)
        # Zenoh's congestion control drops (datagram semantics, as UDP may): the emulator's burst of due
        # packets into a starved session's send queue arrived 16-17 of 98 in two suite runs (load 4-30).
        # So what arrives is some of what the emulator let through, never more, each once.
        first = remote.recv_from(DELIVERY_TIMEOUT_S)
        received = [] if first is None else [first[0]]
        received += [data for data, _ in iter(lambda: remote.recv_from(0.3), None)]
        received = [data for data in received if data != b"path up"]  # a late one of the path's probes
        counters = operator.outgoing_counters
        assert counters.offered == 200 and 0 < counters.delivered < 200
        assert 0 < len(received) <= counters.delivered
        assert len(set(received)) == len(received)
    finally:
        operator.close()
        remote.close()
