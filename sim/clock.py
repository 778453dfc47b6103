"""The worker's real-time clock: one slot of wall time per display frame, with a bounded catch-up.

Every frame simulates exactly one frame period of sim time, never more, so the work per
frame is bounded and an overloaded worker cannot spiral (more lag, more catch-up work, more
lag). The slots are laid on the wall clock from the start: a frame that starts late (an OS
hiccup, a slow publish) is caught up by running the next frames back to back, which keeps
sim time locked to wall time on average. The catch-up is bounded by ``max_lag``: when the
schedule falls further behind than that, the excess is given up for good (``dropped``)
and the kites fly in slow motion, at ``period / frame cost`` of real time, instead of
trying to run faster than the machine can.

    clock = FrameClock(period=1 / 60, max_lag=0.1, now=time.perf_counter())
    while flying:
        time.sleep(clock.wait(time.perf_counter()))
        lag = clock.begin(time.perf_counter())  # s behind this frame's slot, <= max_lag
        ...  # step one period, publish
"""

from __future__ import annotations

MAX_LAG = 0.1  # s: a hiccup up to this long is caught up; beyond it the kites slow down


class FrameClock:
    """Slots of ``period`` seconds on a monotonic wall clock; see the module docstring."""

    def __init__(self, period: float, now: float, max_lag: float = MAX_LAG):
        if not period > 0:
            raise ValueError(f"period: must be > 0 s, got {period!r}")
        self.period = period
        self.max_lag = max(0.0, max_lag)
        self.slot = now  # when the next frame is due, s on the wall clock
        self.frames = 0
        self.dropped = 0.0  # s of wall time given up in total (sim time that never happened)
        self.lag = 0.0  # s the current frame started behind its slot

    def wait(self, now: float) -> float:
        """Seconds until the next frame is due (0 when it already is)."""
        return max(0.0, self.slot - now)

    def begin(self, now: float) -> float:
        """Start the frame due now; returns how far behind its slot it starts (s, at most ``max_lag``)."""
        lag = now - self.slot
        if lag > self.max_lag:
            self.dropped += lag - self.max_lag
            self.slot = now - self.max_lag
            lag = self.max_lag
        self.lag = max(0.0, lag)
        self.slot += self.period
        self.frames += 1
        return self.lag
