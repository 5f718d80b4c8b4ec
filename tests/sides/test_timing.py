"""DeadlineLoop: absolute deadlines, missed ticks counted, the schedule starting at the first wait."""

from dualtwin.sides.timing import DeadlineLoop


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds


def test_setup_time_before_the_first_tick_is_not_a_missed_tick():
    clock = FakeClock()
    loop = DeadlineLoop(500.0, clock=clock, sleep=clock.sleep)
    clock.now += 0.05  # e.g. a garbage collection before the loop starts
    for _ in range(10):
        loop.wait()
    assert loop.missed == 0 and loop.ticks == 10
    assert abs(clock.now - (100.05 + 9 * 0.002)) < 1e-9  # on absolute deadlines, no drift


def test_a_stalled_tick_skips_ahead_and_counts_what_it_missed():
    clock = FakeClock()
    loop = DeadlineLoop(500.0, clock=clock, sleep=clock.sleep)
    loop.wait()
    loop.wait()
    clock.now += 0.0101  # a tick that took 10.1 ms
    assert loop.wait() > 0.002
    assert loop.missed == 4
    before = clock.now
    loop.wait()
    assert clock.now > before  # back on the schedule: it sleeps again
