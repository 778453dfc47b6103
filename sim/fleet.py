"""The kites a worker flies: its flocks, each kite's name, site, imagery and head, the worker's sim
clock and the wind they fly in. No network and no threads: ``sim.worker``'s loop calls it between
frames, and only ``new_flock`` runs elsewhere (on ``sim.control``'s builder thread).

    fleet = Fleet(scene, site="Tokyo")
    fleet.sim_time += period
    steps, kite_steps = fleet.step()   # every flock brought to the sim clock; its sleeping kites stay as they are

Kites of one spec (imagery aside: it does not change how a kite moves) share one ``Flock``
(``kite.scene.scene_flocks``). Each display frame advances every flock to the sim clock:
``round((t - flock.time) / dt)`` steps, in one compiled call, so a flock's time stays within dt/2
of the clock, whatever its dt.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from kite import codec
from kite.codec import Rejected
from kite.collide import MAX_PASSES, SELECT_EVERY, Bodies, Contacts
from kite.flock import Flock
from kite.scene import Scene, SceneKite, scene_flocks
from kite.spec import KiteSpec


@dataclass
class Batch:
    """One flock and its kites' names, in the flock's order."""

    flock: Flock
    names: list[str]
    previous: np.ndarray | None = None  # (K, 3, N) positions at the last frame, to tell kites at rest (sim.frames)


@dataclass
class Kite:
    name: str
    site: str
    imagery: str
    head: tuple[float, float, float]  # m, as last commanded
    heading: float  # rad
    batch: Batch


class Fleet:
    """A worker's kites in their flocks; see the module docstring."""

    def __init__(self, scene: Scene, site: str = ""):
        self.scene = scene  # integrator, dt and dtype of the flocks a new spec needs
        self.site = site  # of a kite whose scene entry names none
        self.wind: tuple[float, float, float] = tuple(scene.wind)  # m/s, what every flock flies in now
        self.wind_time: float | None = None  # the ``time`` of that wind, from kites/wind; None: the scene's own
        self.sim_time = 0.0  # s: the worker's sim clock; every flock is stepped to it
        # The waves' clock is the wall clock's (Unix time) when the sim clock started, plus the
        # sim clock: workers on different hosts ride the same waves at the same moment, and a
        # viewer draws the surface at its own wall clock (kite/water.py).
        self.wave_epoch = time.time()
        self.batches: list[Batch] = []
        self.kites: dict[str, Kite] = {}
        self.guard_events = 0  # kites the guard caught, summed over step calls
        self.unrecovered = 0  # kites frozen at their last good state, summed over step calls
        self.anchors = 0  # head moves applied
        self.added = 0
        self.removed = 0
        # Contacts within the worker (kite/collide.py): the scene's [collisions] within.
        self.collides = scene.collisions is not None and scene.collisions.within
        self.contacts = 0  # resolved, summed over narrow phases
        self.collision_s = 0.0  # s spent in the broad and narrow phases, summed
        self.last_contacts: Contacts | None = None  # the last frame's, for the benchmarks
        by_name = {k.name: k for k in scene.kites}
        for flock, names in scene_flocks(scene):
            flock.wave_epoch = self.wave_epoch
            batch = Batch(flock, list(names))
            self.batches.append(batch)
            for k, kite_name in enumerate(names):
                sk = by_name[kite_name]
                self.kites[kite_name] = Kite(
                    kite_name, sk.site or site, sk.spec.imagery, sk.head, float(flock.headings[k]), batch
                )

    # -- physics -----------------------------------------------------------------------------

    def step(self, remote: tuple = ()) -> tuple[int, int]:
        """Bring every flock to the sim clock; returns (flock steps, kite steps). ``remote``: other
        workers' kites as kite.collide.Bodies (owners from 1, sim.contacts), moved on by their
        velocities through the frame, for this worker's kites to touch.

        With contacts (``collides``, kite/collide.py), the frame's broad phase comes first; then
        every ``SELECT_EVERY`` steps (of the flock with the shortest dt) the candidates in reach are
        picked, and while there are some, the narrow phase follows every step; while there are
        none, those steps go in one call. A grabbed head travels its share of the way in each part."""
        self._turn_wind()
        if not self.collides and not remote:
            return self._step_to(self.sim_time, 1.0)
        live = [b.flock for b in self.batches if b.flock.n_kites]
        start = min((f.time for f in live), default=self.sim_time)
        frame_s = max(self.sim_time - start, 0.0)
        contacts = Contacts([Bodies.of_flock(f) for f in live] + list(remote), frame_s, within=self.collides)
        if not contacts.pairs:  # nothing can touch in this frame: one call, as without contacts
            self.collision_s += contacts.seconds
            self.last_contacts = contacts
            return self._step_to(self.sim_time, 1.0)
        passes = max(1, min(MAX_PASSES, round(frame_s / min((f.dt for f in live), default=frame_s or 1.0))))
        interval = frame_s / passes
        steps = kite_steps = 0
        j = 0
        while j < passes:
            active = contacts.select(interval)
            chunk = min(passes - j, 1 if active else SELECT_EVERY)
            for _ in range(SELECT_EVERY if active else 1):
                if j >= passes:
                    break
                a, b = self._step_to(start + frame_s * (j + chunk) / passes, chunk / (passes - j))
                steps, kite_steps = steps + a, kite_steps + b
                if remote:
                    contacts.carry(interval * chunk)
                j += chunk
                if active:
                    contacts.resolve(interval)
        self.contacts += contacts.contacts
        self.collision_s += contacts.seconds
        self.last_contacts = contacts
        return steps, kite_steps

    def _step_to(self, t: float, share: float) -> tuple[int, int]:
        steps = kite_steps = 0
        for batch in self.batches:
            flock = batch.flock
            n = round((t - flock.time) / flock.dt)
            if n < 1 or flock.n_kites == 0:
                continue
            frozen = int(flock.counts.unrecovered.sum())
            awake = flock.n_kites - flock.n_asleep  # a kite woken since the last frame steps in this call
            self.guard_events += flock.step(n, share)
            self.unrecovered += int(flock.counts.unrecovered.sum()) - frozen
            steps += n
            kite_steps += n * awake
        return steps, kite_steps

    def _turn_wind(self) -> None:
        """A turning wind (the scene's ``wind.turn_period``): the wind as set, turned about z by the
        wall clock's share of a turn (the waves' clock: workers on different hosts turn together)."""
        period = self.scene.wind_turn_s
        if period is None:
            return
        angle = 2.0 * math.pi * ((self.wave_epoch + self.sim_time) / period % 1.0)
        c, s = math.cos(angle), math.sin(angle)
        x, y, z = self.wind
        turned = (c * x - s * y, s * x + c * y, z)
        for batch in self.batches:
            batch.flock.set_wind(turned)

    @property
    def asleep(self) -> int:
        """Kites not stepped now: settled in still air (kite.flock, "Sleeping")."""
        return sum(batch.flock.n_asleep for batch in self.batches)

    def set_wind(self, wind: codec.Wind) -> None:
        """Fly every flock in ``wind`` from the next step on (microseconds)."""
        self.wind, self.wind_time = wind.velocity, wind.time
        for batch in self.batches:
            batch.flock.set_wind(self.wind)

    def move_head(self, kite: Kite, anchor: codec.Anchor) -> None:
        """A grab: ``kite``'s head travels to the anchor during the next step call."""
        if not len(kite.batch.flock.topology.pinned):
            raise Rejected("free-kite", f"{kite.name} has no pinned point to move: it floats free")
        kite.batch.flock.move_head(kite.batch.names.index(kite.name), anchor.head, anchor.heading)
        kite.head = anchor.head
        if anchor.heading is not None:
            kite.heading = anchor.heading
        self.anchors += 1

    def guard_by_kite(self) -> dict[str, codec.GuardCount]:
        """The kites the guard ever caught, with their counts (Flock.counts), so a display can point at them."""
        out = {}
        for batch in self.batches:
            counts = batch.flock.counts
            for k in map(int, counts.events.nonzero()[0]):
                out[batch.names[k]] = codec.GuardCount(int(counts.events[k]), int(counts.unrecovered[k]))
        return out

    # -- kites coming and going ------------------------------------------------------------

    def batch_for(self, spec: KiteSpec) -> Batch | None:
        """The flock that kites of ``spec`` join: imagery does not change how a kite moves."""
        motion = spec.replace(imagery=KiteSpec.imagery)
        return next((b for b in self.batches if b.flock.spec.replace(imagery=KiteSpec.imagery) == motion), None)

    def new_flock(self, sk: SceneKite) -> Flock:
        """A flock for a new spec: its stable dt and topology take 0.1 to 3 s to work out (kite.stability)."""
        return Flock(
            sk.spec,
            heads=[sk.head],
            headings=[sk.heading],
            integrator=self.scene.integrator,
            dt=self.scene.dt,
            dtype=self.scene.dtype,
            wind=self.wind,
            planes=self.scene.planes,
            water=self.scene.water,
        )

    def attach(self, sk: SceneKite, flock: Flock | None) -> Kite:
        """Fly ``sk``: in ``flock`` (new, holding just this kite) or else in the existing flock of its spec."""
        if flock is None:
            batch = self.batch_for(sk.spec)
            batch.flock.add_kite(sk.head, sk.heading)
            batch.names.append(sk.name)
        else:
            flock.time = self.sim_time
            flock.wave_epoch = self.wave_epoch
            flock.set_wind(self.wind)  # it may have changed while the flock was built
            batch = Batch(flock, [sk.name])
            self.batches.append(batch)
        kite = Kite(sk.name, sk.site or self.site, sk.spec.imagery, sk.head, sk.heading, batch)
        self.kites[sk.name] = kite
        self.added += 1
        return kite

    def remove(self, name: str) -> Kite:
        """Stop flying ``name``; Rejected("unknown-kite") if it does not fly here."""
        kite = self.kites.get(name)
        if kite is None:
            raise Rejected("unknown-kite", f"{str(name)[:64]!r} does not fly here")
        batch = kite.batch
        index = batch.names.index(name)
        batch.flock.remove_kite(index)
        batch.names.pop(index)
        if not batch.names:
            self.batches.remove(batch)
        del self.kites[name]
        self.removed += 1
        return kite
