"""viser's message buffers woken from their own event loop only: the fix for a crash of the console process.

viser 1.1.1 (`viser.infra._async_message_buffer.AsyncMessageBuffer.push`) calls `message_event.set()`
on an `asyncio.Event` from whichever thread pushes a message: our update loop, the heartbeat's pings,
viser's own callback pool. `asyncio.Event.set()` iterates the event's waiters and resolves their futures;
both belong to the event loop's thread, which appends and removes a waiter every time a page's window
generator waits. Now and then the two meet and the pushing thread dies with `RuntimeError: deque mutated
during iteration` (seen in CI, taking the console down under load).

Every such push is followed by `event_loop.call_soon_threadsafe(message_event.set)` (at once, or at the
end of the `atomic()` block it is in), and the only reader of the event is that loop's
`await message_event.wait()`, which then reads the buffer's counter itself. So a `set()` from another
thread adds nothing but the race: `LoopOnlyEvent` ignores it and lets the thread-safe wake do the work.
`install()` gives every buffer made afterwards such an event; it is idempotent.
"""

from __future__ import annotations

import asyncio
import functools

from viser.infra import _async_message_buffer

_INSTALLED_MARK = "_dualtwin_loop_only_event"


class LoopOnlyEvent(asyncio.Event):
    """An asyncio.Event whose `set()` acts only on the thread running `loop`; elsewhere it is a no-op."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        super().__init__()
        self.home_loop = loop

    def set(self) -> None:
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is self.home_loop:
            super().set()


def install() -> None:
    """Make every AsyncMessageBuffer created from now on wake its consumers from its own loop only."""
    buffer_class = _async_message_buffer.AsyncMessageBuffer
    if getattr(buffer_class, _INSTALLED_MARK, False):
        return
    original_init = buffer_class.__init__

    @functools.wraps(original_init)
    def init_with_loop_only_event(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        self.message_event = LoopOnlyEvent(self.event_loop)

    buffer_class.__init__ = init_with_loop_only_event
    setattr(buffer_class, _INSTALLED_MARK, True)
