"""A rate limit for what a person drags: at most ``rate_hz`` sends a second, and always the last value.

The wand, the grab gizmo and the tracked camera each produce a stream of poses (the browser
reports a drag every 50 ms, a camera on every mouse move). The key space wants them bounded
(wind and anchors at <= 20 Hz, cameras at <= 10 Hz), but dropping the excess must never drop
the pose the hand stopped at: a value that arrives too early is kept and sent by ``poll``
once its turn comes (the render loop polls every tick).

    throttle = Throttle(20.0, send)
    throttle.offer(value, now)   # sends at once if the last send is 1/20 s old, else keeps it
    throttle.poll(now)           # sends the kept value when its turn has come

``send`` runs outside the lock; two sends are always at least 1/rate_hz apart, so they cannot
overtake each other.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

_NOTHING = object()


class Throttle:
    """See the module docstring. ``now`` is any monotonic clock in seconds."""

    def __init__(self, rate_hz: float, send: Callable[[Any], None]):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz: must be > 0, got {rate_hz!r}")
        self.interval = 1.0 / rate_hz
        self._send = send
        self._last = -float("inf")
        self._pending: Any = _NOTHING
        self._lock = threading.Lock()
        self.sent = 0

    def offer(self, value: Any, now: float) -> bool:
        """Send ``value`` now if allowed, else keep it (replacing any kept value); True if sent."""
        with self._lock:
            if now - self._last < self.interval:
                self._pending = value
                return False
            self._last = now
            self._pending = _NOTHING
            self.sent += 1
        self._send(value)
        return True

    def poll(self, now: float) -> bool:
        """Send the kept value if its turn has come; True if sent."""
        with self._lock:
            if self._pending is _NOTHING or now - self._last < self.interval:
                return False
            value, self._pending = self._pending, _NOTHING
            self._last = now
            self.sent += 1
        self._send(value)
        return True

    @property
    def pending(self) -> bool:
        return self._pending is not _NOTHING
