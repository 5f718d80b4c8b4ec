"""UdpTransport on 127.0.0.1: addressing, replying to the last peer, timeouts, limits, counters, fuzzing."""

import random
import socket
import time

import pytest

from dualtwin.errors import ConfigError, LinkError
from dualtwin.link import Transport, UdpConfig, UdpTransport, decode, encode
from dualtwin.link.messages import PoseFrame


@pytest.fixture
def server():
    with UdpTransport(UdpConfig()) as transport:
        yield transport


@pytest.fixture
def client(server):
    host, port = server.local_address
    with UdpTransport(UdpConfig(remote_host=host, remote_port=port)) as transport:
        yield transport


def test_binds_loopback_on_an_ephemeral_port_by_default(server):
    host, port = server.local_address
    assert host == "127.0.0.1"
    assert port > 0
    assert isinstance(server, Transport)


def test_server_without_remote_replies_to_the_last_sender(server, client):
    client.send(b"ping")
    assert server.recv(timeout_s=1.0) == b"ping"
    assert server.peer_address == client.local_address
    server.send(b"pong")
    assert client.recv(timeout_s=1.0) == b"pong"


def test_counters_count_datagrams_and_bytes(server, client):
    for size in (10, 20, 30):
        client.send(bytes(size))
    for _ in range(3):
        assert server.recv(timeout_s=1.0) is not None
    assert (client.counters.datagrams_sent, client.counters.bytes_sent) == (3, 60)
    assert (server.counters.datagrams_received, server.counters.bytes_received) == (3, 60)


def test_recv_returns_none_on_timeout_and_on_an_empty_poll(server):
    start = time.monotonic()
    assert server.recv(timeout_s=0.05) is None
    assert time.monotonic() - start < 1.0
    assert server.recv(timeout_s=0) is None


def test_send_without_any_peer_raises_link_error(server):
    with pytest.raises(LinkError, match="no peer"):
        server.send(b"x")


def test_oversize_datagrams_are_refused_on_send_and_dropped_on_receive(client):
    with pytest.raises(LinkError, match="max_datagram_bytes"):
        client.send(bytes(client.config.max_datagram_bytes + 1))
    with UdpTransport(UdpConfig(max_datagram_bytes=100)) as small:
        host, port = small.local_address
        with UdpTransport(UdpConfig(remote_host=host, remote_port=port)) as sender:
            sender.send(bytes(101))
            sender.send(bytes(100))
            assert small.recv(timeout_s=1.0) == bytes(100)
            assert small.counters.datagrams_oversize == 1


def test_datagrams_from_strangers_are_ignored_when_a_remote_is_set(server, client):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        stranger.sendto(b"intruder", client.local_address)
        client.send(b"hello")
        server.recv(timeout_s=1.0)
        server.send(b"reply")
        assert client.recv(timeout_s=1.0) == b"reply"
        assert client.counters.datagrams_ignored == 1


def test_closed_transport_raises_link_error_and_close_is_idempotent():
    transport = UdpTransport()
    transport.close()
    transport.close()
    with pytest.raises(LinkError):
        transport.recv(timeout_s=0)
    with pytest.raises(LinkError):
        transport.send(b"x")


@pytest.mark.parametrize(
    "values",
    [
        {"bind_port": 70000},
        {"remote_host": "127.0.0.1"},
        {"remote_host": "127.0.0.1", "remote_port": 0},
        {"max_datagram_bytes": 0},
        {"bind_host": ""},
    ],
)
def test_bad_config_raises_config_error(values):
    with pytest.raises(ConfigError):
        UdpConfig(**values)


def test_unresolvable_bind_host_raises_link_error():
    with pytest.raises(LinkError, match="resolve"):
        UdpTransport(UdpConfig(bind_host="no-such-host.invalid"))


def test_messages_cross_the_socket_and_fuzzed_datagrams_only_raise_link_error(server, client):
    frame = PoseFrame(position_m=(0.1, 0.2, 0.3), gripper=9, seq=1)
    client.send(encode(frame))
    assert decode(server.recv(timeout_s=1.0)) == frame
    rng = random.Random(11)
    sent = 200
    for _ in range(sent):
        client.send(rng.randbytes(rng.randint(0, 300)))
    outcomes = {"decoded": 0, "rejected": 0}
    for _ in range(sent):
        data = server.recv(timeout_s=1.0)
        assert data is not None
        try:
            decode(data)
            outcomes["decoded"] += 1
        except LinkError:
            outcomes["rejected"] += 1
    assert sum(outcomes.values()) == sent


def test_send_to_and_recv_from_name_the_addresses_and_leave_the_peer_alone(server, client):
    other = UdpTransport(UdpConfig())
    try:
        other.send_to(b"to the server", server.local_address)
        data, source = server.recv_from(timeout_s=1.0)
        assert (data, source[:2]) == (b"to the server", other.local_address)
        server.send_to(b"back", source)
        assert other.recv(timeout_s=1.0) == b"back"
        assert client.peer_address == server.local_address  # send_to did not move the client's peer
        client.send_to(b"via send_to", server.local_address)
        assert server.recv(timeout_s=1.0) == b"via send_to"
    finally:
        other.close()


def test_a_socket_that_does_not_learn_its_peer_keeps_none(client):
    with UdpTransport(UdpConfig(learn_peer=False)) as quiet:
        client.send_to(b"x", quiet.local_address)
        assert quiet.recv_from(timeout_s=1.0)[0] == b"x"
        assert quiet.peer_address is None


def test_send_to_an_unusable_address_raises_link_error(server):
    with pytest.raises(LinkError, match="failed"):
        server.send_to(b"x", ("not an address", "port"))
    with pytest.raises(LinkError, match="exceeds"):
        server.send_to(bytes(2000), ("127.0.0.1", 9))
