"""A worker's status (``kites/sim/<worker>/status``): a ``codec.Status`` every ``STATUS_PERIOD``, reliable
at the default priority; its fields and their units are in ``codec.Status`` and docs/wire.md.

    window = Window(time.perf_counter())
    ...                                  # each frame: window.frame(...)
    status = report.status(window, clock, now)   # rates over the window, totals since the start

Rates are over the window since the last status; totals come from the pieces that count them
(the fleet, the frames, the wind, the router, the rejections).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from kite import codec
from kite.codec import Rejections
from sim.clock import FrameClock
from sim.fleet import Fleet
from sim.frames import REST_SPEED, Frames
from sim.link import Router
from sim.wind import WindFeed

STATUS_PERIOD = 0.5  # s


@dataclass
class Window:
    """What happened since the last status, to report rates over it."""

    wall0: float
    sim: float = 0.0  # s of sim time flown
    frames: int = 0
    steps: int = 0  # flock steps (each steps all of a flock's kites)
    kite_steps: int = 0
    step_s: float = 0.0  # wall time in Flock.step
    publish_s: float = 0.0  # wall time encoding and putting frames
    busy_s: float = 0.0  # wall time working (not waiting for the next frame)
    dropped0: float = 0.0
    lag_max: float = 0.0
    collision0: float = 0.0  # the fleet's collision_s at the window's start
    contacts0: int = 0  # and its contacts

    def frame(
        self, period: float, steps: int, kite_steps: int, lag: float, t0: float, t1: float, t2: float, t3: float
    ) -> None:
        """One frame of ``period`` s of sim time: busy from ``t0``, stepping ``t1`` to ``t2``, publishing to ``t3``."""
        self.sim += period
        self.frames += 1
        self.steps += steps
        self.kite_steps += kite_steps
        self.step_s += t2 - t1
        self.publish_s += t3 - t2
        self.busy_s += t3 - t0
        self.lag_max = max(self.lag_max, lag)


@dataclass(kw_only=True)
class Report:
    """Builds a worker's status from the pieces that know each field."""

    worker: str
    site: str
    integrator: str
    fleet: Fleet
    frames: Frames
    winds: WindFeed
    router: Router
    rejections: Rejections
    neighbours: object = None  # sim.contacts.Neighbours, when the scene's kites touch other workers'

    def _between(self) -> dict:
        """The status' fields of the contacts between workers (sim.contacts)."""
        n = self.neighbours
        if n is None:
            return {}
        t = n.tally
        wait_ms = 1e3 * t.wait_s / t.waited_frames if t.waited_frames else 0.0
        return {"remote_kites": t.remote_kites, "remote_penetrating": t.penetrating / t.frames if t.frames else 0.0,
                "lockstep_group": t.group, "lockstep_wait_ms": wait_ms, "peers_left": t.left}  # fmt: skip

    def status(self, w: Window, clock: FrameClock, now: float) -> codec.Status:
        """The status at ``now`` (perf_counter s) over window ``w``."""
        fleet, frames = self.fleet, self.frames
        wall = max(now - w.wall0, 1e-9)
        n_frames = max(w.frames, 1)
        dts = [b.flock.dt for b in fleet.batches]
        return codec.Status(
            worker=self.worker,
            site=self.site,
            t=fleet.sim_time,
            t_send=time.time(),
            kites=tuple(fleet.kites),
            dt=min(dts) if dts else 0.0,
            integrator=self.integrator,
            fps=frames.fps,
            encoding=frames.encoding,
            segments=frames.segments,
            steps_per_s=w.steps / wall,
            kite_steps_per_s=w.kite_steps / wall,
            realtime_factor=w.sim / wall,
            step_cost_ms=1e3 * w.step_s / n_frames,  # per frame, all flocks
            publish_cost_ms=1e3 * w.publish_s / n_frames,
            frame_budget_ms=1e3 * frames.period,
            load=w.busy_s / wall,
            lag_s=clock.lag,
            lag_max_s=w.lag_max,
            behind=clock.dropped > w.dropped0,
            dropped_s=clock.dropped,
            guard_events=fleet.guard_events,
            unrecovered=fleet.unrecovered,
            guard=fleet.guard_by_kite(),
            frames_sent=frames.sent,
            anchors=fleet.anchors,
            kites_added=fleet.added,
            kites_removed=fleet.removed,
            wind=fleet.wind,
            wind_applied=self.winds.applied,
            wind_latency_ms=self.winds.latency_ms(),
            connected=self.router.connected,
            reconnects=self.router.reconnects,
            rejected=self.rejections.as_dict(),
            rejected_total=self.rejections.total,
            frame_rates=frames.rates,
            rest_speed=REST_SPEED,
            cameras=tuple(frames.views.counted),
            kites_unseen=frames.unseen,
            kites_at_rest=frames.at_rest,
            frames_skipped=frames.skipped,
            kites_asleep=fleet.asleep,
            collisions=self.neighbours.mode if self.neighbours is not None else "within" if fleet.collides else "",
            **self._between(),
            contacts_per_s=(fleet.contacts - w.contacts0) / wall,
            collision_cost_ms=1e3 * (fleet.collision_s - w.collision0) / n_frames,
        )
