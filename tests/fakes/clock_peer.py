"""The operator's half of the heartbeat exchange, for tests that stream hand-made poses at a remote.

A RemoteSide drops every pose until it has estimated the operator's clock offset; a test that plays the
operator itself calls `sync_clocks` first, as the real OperatorSide's heartbeats would.
"""

from collections.abc import Callable

from dualtwin.errors import DualTwinError
from dualtwin.link.heartbeats import HeartbeatExchange
from dualtwin.link.messages import Heartbeat, Role, decode, encode, now_us
from dualtwin.link.transport import Transport
from dualtwin.runtime.clock import Clock


def sync_clocks(
    operator_end: Transport,
    clock: Clock,
    step: Callable[[], None],
    *,
    steps: int = 5,
    max_steps: int = 100,
    others: list | None = None,
) -> HeartbeatExchange:
    """Play the operator's heartbeats until the remote has an estimate; return the operator's exchange.

    `step` lets the remote run (a RemoteSide's tick, or a short wait for one in another process); it is
    called `steps` times in all (more if the exchange needs them, up to max_steps), so that a remote's
    every-5th-tick robot state keeps its phase. The remote has its estimate once the operator's second
    heartbeat (the one that echoes the remote's) is in: the step after it is sent. Other messages that
    arrive meanwhile go to `others` (dropped if None).
    """
    exchange = HeartbeatExchange(Role.OPERATOR, clock)
    operator_end.send(encode(exchange.make()))
    done = False
    for k in range(max_steps):
        step()
        while (data := operator_end.recv(0.0)) is not None:
            message = decode(data)
            if isinstance(message, Heartbeat):
                exchange.take(message, now_us(clock))
            elif others is not None:
                others.append(message)
        if done and k + 1 >= steps:
            return exchange
        if not done and exchange.estimator.offset_us is not None:
            operator_end.send(encode(exchange.make()))
            done = True
    raise DualTwinError(f"the remote did not answer a heartbeat within {max_steps} steps")
