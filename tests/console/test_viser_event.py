"""viser's message event touched from its own loop only (console/viser_event.py): a set() from another
thread leaves the loop's waiters alone, and a push from another thread still reaches the page's consumer."""

import asyncio
import collections
import threading

import pytest
from viser._messages import RunJavascriptMessage
from viser.infra._async_message_buffer import AsyncMessageBuffer

from dualtwin.console.viser_event import LoopOnlyEvent, install

GUARD_S = 10.0  # bounds each wait so that a broken wake fails the test instead of hanging it


class IterationProbe(collections.deque):
    """A waiter deque that records the threads that iterate it."""

    def __init__(self, *args):
        super().__init__(*args)
        self.iterated_by: set[int] = set()

    def __iter__(self):
        self.iterated_by.add(threading.get_ident())
        return super().__iter__()


@pytest.fixture
def loop():
    event_loop = asyncio.new_event_loop()
    thread = threading.Thread(target=event_loop.run_forever, daemon=True)
    thread.start()
    yield event_loop
    event_loop.call_soon_threadsafe(event_loop.stop)
    thread.join(GUARD_S)
    event_loop.close()


def set_from_this_thread_while_the_loop_waits(event: asyncio.Event, loop) -> tuple[IterationProbe, bool]:
    """Park a waiter on the loop, set the event from this thread; return the probe and whether it woke."""
    probe = IterationProbe()

    async def park():
        event._waiters = probe  # the attribute asyncio.Event keeps its waiters in
        parked.set()
        await event.wait()

    parked = threading.Event()
    waiter = asyncio.run_coroutine_threadsafe(park(), loop)
    assert parked.wait(GUARD_S)
    asyncio.run_coroutine_threadsafe(asyncio.sleep(0), loop).result(GUARD_S)  # the waiter is in the deque
    event.set()
    asyncio.run_coroutine_threadsafe(asyncio.sleep(0), loop).result(GUARD_S)
    woke = waiter.done()
    loop.call_soon_threadsafe(event.set)
    waiter.result(GUARD_S)
    return probe, woke


def test_plain_asyncio_event_iterates_the_loops_waiters_from_the_setting_thread(loop):
    """The race the fix removes: this is what the probe below must not see."""
    probe, woke = set_from_this_thread_while_the_loop_waits(asyncio.Event(), loop)
    assert threading.get_ident() in probe.iterated_by
    assert woke


def test_loop_only_event_ignores_a_set_from_another_thread_and_wakes_on_the_threadsafe_one(loop):
    event = LoopOnlyEvent(loop)
    probe, woke = set_from_this_thread_while_the_loop_waits(event, loop)
    assert threading.get_ident() not in probe.iterated_by
    assert not woke  # only the call_soon_threadsafe set() woke it
    assert event.is_set()


def consume_first_window(buffer: AsyncMessageBuffer, loop):
    async def first():
        generator = buffer.window_generator(client_id=1)
        try:
            return await generator.__anext__()
        finally:
            await generator.aclose()

    return asyncio.run_coroutine_threadsafe(first(), loop)


@pytest.mark.parametrize("atomic", [False, True])
def test_a_push_from_another_thread_reaches_the_consumer_of_a_buffer_made_after_install(loop, atomic):
    install()
    install()  # idempotent
    buffer = AsyncMessageBuffer(loop, persistent_messages=False)
    assert isinstance(buffer.message_event, LoopOnlyEvent) and buffer.message_event.home_loop is loop
    window = consume_first_window(buffer, loop)
    asyncio.run_coroutine_threadsafe(asyncio.sleep(0.05), loop).result(GUARD_S)  # the consumer waits
    message = RunJavascriptMessage(source="console.log('pushed from a foreign thread')")
    if atomic:
        buffer.atomic_start()
        buffer.push(message)
        buffer.atomic_end()
    else:
        buffer.push(message)
    assert list(window.result(GUARD_S)) == [message]
