"""A flock: K kites of one spec in one batched state, stepped by one integrator, under a guard.

    flock = Flock(KiteSpec(), heads=[(0, 0, 2), (0, 1, 2)], integrator="verlet", dt="auto")
    flock.set_wind((3.0, 0.0, 0.0))
    flock.step(30)          # 30 steps of dt, all kites, in one compiled call
    flock.x                 # (K, N, 3) positions, m

The guard: after every call it checks each kite for non-finite values and over-stretched
springs. A kite that failed is put back to its state before the call and redone with the step
halved, then quartered, ... (``MAX_SUBDIVISIONS`` times); if it still fails it is frozen at
that last good state with its velocity zeroed. Every event is counted per kite. Either way no
non-finite number ever leaves the flock.

Sleeping (``sleep=True``, the default): a kite that has settled in still air is not stepped until
something wakes it. At the end of a step call in still air (the wind exactly zero), every
``sleep.CHECK_S`` of sim time, each awake kite is checked (kite/sleep.py): one whose points all
stayed within ``sleep.SETTLE_DISTANCE`` (1 mm) for ``sleep.SETTLE_S`` (1 s), that the guard did
not catch in that time, whose anchors are where its pinned points are (no grab pending) and, in
water that moves (waves, a current), all of whose points are above the highest crest, falls
asleep: its velocity is zeroed, and from then on its state is left exactly as it is while the
flock's time goes on. Still air and not a steady wind: a tail balanced in a wind is held there
by it, and may sit near a flutter that a disturbance grows out of (docs/bench/notes.md), which
a sleeping kite would never show; moving water is a wind, still water still air. What wakes a
kite, in time for the next step call to step it: ``set_wind`` with a different wind (every
kite), ``move_head`` and ``hang`` (that kite), anchors written directly (noticed at the next
call), and ``wake``, for anything else that changes a kite's state or world: writes through
``x`` and ``v``, a new ``water``, and contacts between kites when they come. Planes do not
move, so a kite resting on the floor stays asleep. A flock whose kites all
sleep costs a few numpy operations a call, no compiled call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from kite import kernels, model, native
from kite.forces import accelerations
from kite.integrators import integrator as integrator_named
from kite.model import LANES
from kite.planes import MAX_PLANES, Plane
from kite.sleep import CHECK_S, SETTLE_DISTANCE, SETTLE_S, still_for
from kite.spec import KiteSpec
from kite.stability import auto_dt
from kite.topology import build_topology
from kite.water import MAX_WAVES, WAVE_PARAMS, Water

MAX_SUBDIVISIONS = 4  # the guard retries down to dt / 16
CG_MAX_ITER = 300
CG_TOL = {np.dtype(np.float32): 1e-5, np.dtype(np.float64): 1e-8}


def heading_rotation(heading: float) -> np.ndarray:
    """(3, 3) rotation about z taking the kite frame's +x (its tail) to ``heading`` radians."""
    c, s = math.cos(heading), math.sin(heading)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class GuardCounts:
    """Per-kite counters; arrays of shape (K,)."""

    events: np.ndarray  # calls in which the kite failed the check at full dt
    subdivisions: np.ndarray  # retries at a smaller dt
    unrecovered: np.ndarray  # calls after which the kite was frozen at its last good state
    cg: np.ndarray = field(default=None)  # (K, 2) implicit_euler: CG iterations, solves that hit the cap

    @property
    def cg_iterations(self) -> np.ndarray:
        return self.cg[:, 0]

    @property
    def cg_unconverged(self) -> np.ndarray:
        """Backward Euler steps whose CG solve stopped at CG_MAX_ITER before converging."""
        return self.cg[:, 1]


def steps_in_blocks(integrator: str, n_kites: int, threads: int) -> bool:
    """Whether a call stepping ``n_kites`` kites on ``threads`` threads runs the fast tier
    (kite/native, ``model.LANES`` kites side by side), where it is built, rather than the
    reference tier one kite at a time.

    The fast tier has velocity Verlet, with every force of the model. A block costs what LANES
    kites cost in it, so blocks pay from half a block per thread on (the C step pays sooner,
    but the same threshold keeps small flocks on one path). Both tiers give the same kite to
    rounding (float64: 1e-12 m after 1 s; float32: within 0.1 mm, its own rounding grown by
    the flutter).
    """
    return integrator_named(integrator).fast_tier and n_kites >= threads * LANES // 2


class Flock:
    """K kites of one spec; see the module docstring."""

    def __init__(
        self,
        spec: KiteSpec,
        heads,
        headings=None,
        integrator: str = "verlet",
        dt: float | str = "auto",
        dtype=np.float32,
        wind=(0.0, 0.0, 0.0),
        guard: bool = True,
        use_native: bool = True,
        planes: tuple[Plane, ...] = (),
        water: Water | None = None,
        sleep: bool = True,
    ):
        self.method = integrator_named(integrator)  # raises ValueError naming the allowed ones
        self.spec = spec
        self.topology = topo = build_topology(spec)
        self.integrator = integrator
        self.dtype = np.dtype(dtype)
        if self.dtype not in CG_TOL:
            raise ValueError(f"dtype: must be float32 or float64, got {self.dtype}")
        self.dt = auto_dt(spec, integrator) if dt == "auto" else float(dt)
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt: must be 'auto' or a number of seconds > 0, got {dt!r}")
        self.guard = guard
        if len(planes) > MAX_PLANES:
            raise ValueError(f"planes: at most {MAX_PLANES}, got {len(planes)}")
        self.planes = tuple(planes)  # kite/planes.py: the points rest on them after every step
        self.water = water  # kite/water.py: what the points float in
        self.time = 0.0
        # The wave clock at self.time = 0, s: a worker sets the wall clock's (sim.fleet), so that
        # kites on different hosts ride the same waves at the same moment.
        self.wave_epoch = 0.0
        self._wind = np.zeros(3)
        self._params: dict[float, np.ndarray] = {}
        t = self.dtype
        self._g = model.geometry(spec, topo, t)
        # Flocks of fast-tier integrators step in blocks in kite/native's C step where it was
        # built (``uses_blocks``), one kite at a time otherwise.
        self._block_step = native.block_step(t) if use_native and self.method.fast_tier else None
        self._bg = model.block_geometry(spec, topo, t) if self._block_step is not None else None
        self._backup = (np.zeros(0, t),) * 3  # the state before a step call, for the guard
        self._block_work = np.zeros((0, 5, topo.n_points, 3, LANES), t)  # native.work_planes when first needed
        self._block_planes = np.zeros((0, 5), np.uint64)
        self._block_flags = np.zeros((0, LANES), np.uint8)
        self._block_kites = np.zeros((0, LANES), np.int64)
        n = topo.n_points
        # Positions and velocities are stored one plane per coordinate, (K, 3, N), for the
        # kernels; ``x`` and ``v`` are (K, N, 3) views of them.
        self._x = np.zeros((0, 3, n), t)
        self._xl = np.zeros((0, 3, n), t)  # the positions' compensation terms (kernels.py)
        self._v = np.zeros((0, 3, n), t)
        self.anchors = np.zeros((0, len(topo.pinned), 3), t)
        self.headings = np.zeros(0)
        self.counts = GuardCounts(*(np.zeros(0, np.int64) for _ in range(3)), np.zeros((0, 2), np.int64))
        self._sleep = sleep
        self._asleep = np.zeros(0, np.bool_)  # (K,) the kites not stepped
        self._still_x = np.zeros((0, 3, n), t)  # (K, 3, N) where each kite was when it last moved (sleep.still_for)
        self._still_since = np.zeros(0)  # (K,) sim time of that, s; inf: not yet known
        self._checked_at = -math.inf  # sim time of the last check, s
        heads = np.asarray(heads, float).reshape(-1, 3)
        headings = np.zeros(len(heads)) if headings is None else np.asarray(headings, float).reshape(-1)
        for head, heading in zip(heads, headings, strict=True):
            self.add_kite(head, heading)
        self.set_wind(wind)

    # -- the kites -----------------------------------------------------------------------

    @property
    def n_kites(self) -> int:
        return self._x.shape[0]

    @property
    def x(self) -> np.ndarray:
        """(K, N, 3) positions, m: a view, writable."""
        return self._x.transpose(0, 2, 1)

    @property
    def v(self) -> np.ndarray:
        """(K, N, 3) velocities, m/s: a view, writable."""
        return self._v.transpose(0, 2, 1)

    def add_kite(self, head, heading: float = 0.0) -> int:
        """Add a kite released flat and at rest, its head centre at ``head``; returns its index."""
        head = np.asarray(head, float)
        if head.shape != (3,) or not np.all(np.isfinite(head)):
            raise ValueError(f"head: must be 3 finite numbers, got {head!r}")
        if not math.isfinite(heading):
            raise ValueError(f"heading: must be a finite angle in radians, got {heading!r}")
        rest = self.topology.rest_positions @ heading_rotation(heading).T + head
        self._x = np.concatenate([self._x, rest.T[None].astype(self.dtype)])
        self._xl = np.concatenate([self._xl, np.zeros((1, *rest.T.shape), self.dtype)])
        self._v = np.concatenate([self._v, np.zeros((1, *rest.T.shape), self.dtype)])
        self.anchors = np.concatenate([self.anchors, rest[None, self.topology.pinned].astype(self.dtype)])
        self.headings = np.append(self.headings, heading)
        for name in ("events", "subdivisions", "unrecovered"):
            setattr(self.counts, name, np.append(getattr(self.counts, name), 0))
        self.counts.cg = np.concatenate([self.counts.cg, np.zeros((1, 2), np.int64)])
        self._add_sleeper()
        return self.n_kites - 1

    def remove_kite(self, index: int) -> None:
        keep = np.arange(self.n_kites) != index
        if keep.all():
            raise IndexError(f"kite index {index} out of range 0..{self.n_kites - 1}")
        self._x, self._xl, self._v = self._x[keep], self._xl[keep], self._v[keep]
        self.anchors = self.anchors[keep]
        self.headings = self.headings[keep]
        for name in ("events", "subdivisions", "unrecovered", "cg"):
            setattr(self.counts, name, getattr(self.counts, name)[keep])
        self._keep_sleepers(keep)

    def hang(self, index: int, head, floor: float | None = None) -> None:
        """Put kite ``index`` at rest hanging straight down from ``head`` in the vertical plane of
        its head edge, and with a ``floor`` height lying on from there along its heading on the
        floor, as a tail longer than its head is high settles.

        A kite released flat swings down as a pendulum; at the default drag (20 1/s) that pendulum
        is overdamped and creeps towards the vertical for tens of seconds, so tests and benchmarks
        about the hanging state start here instead."""
        head = np.asarray(head, float)
        along = self.topology.rest_positions[:, 0]  # the tail along +x, its width along y
        drop = along if floor is None else np.minimum(along, head[2] - floor)
        x = np.column_stack([along - drop, self.topology.rest_positions[:, 1], -drop])
        self.x[index] = x @ heading_rotation(self.headings[index]).T + head
        self._xl[index] = 0.0
        self.v[index] = 0.0
        self.wake(index)

    def move_head(self, index: int, head, heading: float | None = None) -> None:
        """Grab a kite: its pinned points travel to ``head`` (and ``heading``) during the next step call."""
        head = np.asarray(head, float)
        if head.shape != (3,) or not np.all(np.isfinite(head)):
            raise ValueError(f"head: must be 3 finite numbers, got {head!r}")
        if heading is not None:
            self.headings[index] = heading
        rot = heading_rotation(self.headings[index])
        self.anchors[index] = (self.topology.rest_positions[self.topology.pinned] @ rot.T + head).astype(self.dtype)
        self.wake(index)

    # -- the world ---------------------------------------------------------------------

    @property
    def wind(self) -> np.ndarray:
        return self._wind.copy()

    def set_wind(self, wind) -> None:
        w = np.asarray(wind, float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wind: must be 3 finite numbers (m/s), got {wind!r}")
        if not np.array_equal(w, self._wind):
            self.wake()
        self._wind = w
        self._params.clear()

    def params(self, dt: float) -> np.ndarray:
        """The kernels' params for a call at step ``dt`` from now (model.pack_params), kept per dt;
        the waves' phases, which move with the clock, are written again for each call."""
        p = self._params.get(dt)
        if p is None:
            call = model.Call(
                dt=dt, wind=tuple(self._wind), cg_tol=CG_TOL[self.dtype], planes=self.planes, water=self.water,
                wave_time=self.wave_epoch + self.time,
            )  # fmt: skip
            p = self._params[dt] = model.pack_params(self.spec, call, self.dtype)
        elif self.water is not None and self.water.waves:
            at = model.P_WAVES
            p[at : at + WAVE_PARAMS * MAX_WAVES] = self.water.params(self.wave_epoch + self.time)
        return p

    # -- stepping ----------------------------------------------------------------------

    @property
    def fast_tier(self) -> bool:
        """Whether this flock's blocks step in kite/native's C step (else one kite at a time)."""
        return self._block_step is not None

    def uses_blocks(self, n_kites: int) -> bool:
        """Whether a call stepping ``n_kites`` kites runs the fast tier (``steps_in_blocks``)."""
        return self.fast_tier and steps_in_blocks(self.integrator, n_kites, numba.get_num_threads())

    def _advance(self, which: np.ndarray, dt: float, n_steps: int) -> np.ndarray:
        """Step the kites ``which``; returns which of them pass the blow-up check."""
        ok = np.zeros(len(which), np.bool_)
        if self.uses_blocks(len(which)):
            blocks = -(-len(which) // LANES)
            if len(self._block_work) < blocks:
                self._block_work = native.work_planes(blocks, self.topology.n_points, self.dtype)
                self._block_planes = native.plane_addresses(self._block_work)
                self._block_flags = np.zeros((blocks, LANES), np.uint8)
                self._block_kites = np.zeros((blocks, LANES), np.int64)
            state = np.array([a.ctypes.data for a in (self._x, self._xl, self._v, self.anchors)], np.uint64)
            kernels.advance_blocks(
                self._block_step, self.params(dt), self._bg.address, state, self._block_planes, which, n_steps,
                self._block_flags, self._block_kites, ok,
            )  # fmt: skip
            return ok
        run = kernels.advance if len(which) > 1 and numba.get_num_threads() > 1 else kernels.advance_serial
        run(
            self._x, self._xl, self._v, which, self.method.code, n_steps, self.anchors, self._g,
            self.params(dt), CG_MAX_ITER, self.counts.cg, ok,
        )  # fmt: skip
        return ok

    def step(self, n_steps: int = 1, share: float = 1.0) -> int:
        """Advance every awake kite by ``n_steps`` steps of dt (the sleeping ones keep their state,
        the flock's time goes on); returns how many kites the guard caught. ``share``: the part of
        the way to their anchors the pinned points travel in this call (a frame stepped in parts,
        sim.fleet: 1 / the parts left), all of it by default."""
        if n_steps < 1 or self.n_kites == 0:
            return 0
        if share < 1.0:
            anchors = self.anchors
            pinned = self._x[:, :, self.topology.pinned].transpose(0, 2, 1)
            self.anchors = (pinned + share * (anchors - pinned)).astype(self.dtype)
            try:
                return self.step(n_steps)
            finally:
                self.anchors = anchors
        which = self._awake()
        if not len(which):
            self.time += n_steps * self.dt
            return 0
        if self._backup[0].shape != self._x.shape:
            self._backup = tuple(np.empty_like(self._x) for _ in range(3))
        x0, xl0, v0 = self._backup  # kept between calls: a fresh copy each call cost page faults
        blocks = self.uses_blocks(len(which))
        if not blocks and len(which) == self.n_kites:
            np.copyto(x0, self._x)
            np.copyto(xl0, self._xl)
            np.copyto(v0, self._v)
        elif not blocks:  # the guard restores only the kites it stepped
            x0[which], xl0[which], v0[which] = self._x[which], self._xl[which], self._v[which]
        bad = which[~self._advance(which, self.dt, n_steps)]
        caught = len(bad)
        if caught:
            self._still_since[bad] = math.inf  # a kite the guard caught has not settled
            if blocks:  # the fast tier does not write back a kite that fails
                x0[bad], xl0[bad], v0[bad] = self._x[bad], self._xl[bad], self._v[bad]
            self.counts.events[bad] += 1
            if self.guard:
                for depth in range(1, MAX_SUBDIVISIONS + 1):
                    self._x[bad], self._xl[bad], self._v[bad] = x0[bad], xl0[bad], v0[bad]
                    self.counts.subdivisions[bad] += 1
                    bad = bad[~self._advance(bad, self.dt / 2**depth, n_steps * 2**depth)]
                    if not len(bad):
                        break
            if len(bad):
                self._x[bad], self._xl[bad], self._v[bad] = x0[bad], xl0[bad], 0
                self.counts.unrecovered[bad] += 1
        self.time += n_steps * self.dt
        self._fall_asleep(which)
        return caught

    # -- sleeping (the module docstring) -----------------------------------------------

    @property
    def sleep(self) -> bool:
        """Whether settled kites in still air sleep; switching it (either way) wakes every kite."""
        return self._sleep

    @sleep.setter
    def sleep(self, on: bool) -> None:
        self._sleep = bool(on)
        self.wake()

    @property
    def asleep(self) -> np.ndarray:
        """(K,) bool: the kites the next step call leaves as they are (a copy)."""
        return self._asleep.copy()

    @property
    def n_asleep(self) -> int:
        return int(np.count_nonzero(self._asleep))

    def wake(self, index=None) -> None:
        """Step kite ``index`` (an index, an array of them, or None: every kite) from the next
        call on, and start its settling again. Call it after changing a kite's state through
        ``x`` or ``v``; ``set_wind``, ``move_head`` and ``hang`` call it themselves."""
        index = slice(None) if index is None else index
        self._asleep[index] = False
        self._still_since[index] = math.inf

    def _awake(self) -> np.ndarray:
        """The indices of the kites this call steps: the awake ones, and any sleeping kite whose
        anchors were moved without ``move_head``."""
        if not self._asleep.any():
            return np.arange(self.n_kites)
        self.wake(np.flatnonzero(self._asleep & ~self._held()))
        return np.flatnonzero(~self._asleep)

    def _held(self) -> np.ndarray:
        """(K,) bool: each kite's pinned points are on its anchors (no grab pending)."""
        pinned = self._x[:, :, self.topology.pinned]  # (K, 3, P)
        return np.all(self.anchors == pinned.transpose(0, 2, 1), axis=(1, 2))

    def _fall_asleep(self, which: np.ndarray) -> None:
        """After a call that stepped ``which``, every ``CHECK_S`` in still air: the kites
        that have settled fall asleep, their velocities zeroed."""
        if not self._sleep or self._wind.any() or self.time - self._checked_at < CHECK_S * (1 - 1e-9):
            return
        self._checked_at = self.time
        still = np.empty(len(which))
        still_for(self._x, self._still_x, self._still_since, which, self.time, SETTLE_DISTANCE, still)
        settled = which[still >= SETTLE_S * (1 - 1e-9)]
        if len(settled):
            settled = settled[self._held()[settled] & self._out_of_moving_water(settled)]
            self._asleep[settled] = True
            self._v[settled] = 0.0

    def _out_of_moving_water(self, which: np.ndarray) -> np.ndarray:
        """(W,) bool: no point of kite ``which[w]`` is where moving water (waves, a current) can
        reach it: below the highest crest. Still water holds a settled kite as still air does."""
        w = self.water
        if w is None or not (w.waves or any(w.current)):
            return np.ones(len(which), np.bool_)
        return self._x[which, 2].min(axis=1) >= w.crest

    def _add_sleeper(self) -> None:
        """The sleeping state of a kite just added: awake, not yet settled."""
        self._asleep = np.append(self._asleep, False)
        self._still_x = np.concatenate([self._still_x, self._x[-1:]])
        self._still_since = np.append(self._still_since, math.inf)

    def _keep_sleepers(self, keep: np.ndarray) -> None:
        self._asleep, self._still_x = self._asleep[keep], self._still_x[keep]
        self._still_since = self._still_since[keep]

    # -- measurements ------------------------------------------------------------------

    def forces(self, t: float = 0.0) -> np.ndarray:
        """(K, N, 3) total force on every point, N, pinned points included, at the current state,
        ``t`` s after the flock's time (the waves move)."""
        out = np.empty_like(self._x)
        g = self._g._replace(inv_mass=np.ones_like(self._g.inv_mass))
        f = np.empty((3, max(len(g.si), len(g.tris))), self.dtype)
        p = self.params(self.dt)
        for k in range(self.n_kites):
            accelerations(self._x[k], self._v[k], out[k], f, g, p, t)
        return out.transpose(0, 2, 1)

    def anchor_reactions(self) -> np.ndarray:
        """(K, 3) force the anchors exert on each kite, N (what holds it up)."""
        return -self.forces()[:, self.topology.pinned].astype(float).sum(axis=1)

    def stretch(self) -> np.ndarray:
        """(K,) the largest spring length over rest length of each kite."""
        d = self.x[:, self._g.sj] - self.x[:, self._g.si]
        return (np.linalg.norm(d.astype(float), axis=2) / self.topology.rest_length).max(axis=1)

    def energy(self) -> np.ndarray:
        """(K,) kinetic + gravitational + spring energy, J (what drag and wind change)."""
        x, v = self.x.astype(float), self.v.astype(float)
        m = self.topology.mass
        kinetic = 0.5 * np.einsum("n,knd,knd->k", m, v, v)
        gravity = self.spec.gravity * np.einsum("n,kn->k", m, x[:, :, 2])
        length = np.linalg.norm(x[:, self._g.sj] - x[:, self._g.si], axis=2)
        springs = 0.5 * np.sum(self.topology.stiffness * (length - self.topology.rest_length) ** 2, axis=1)
        return kinetic + gravity + springs


def compile_kernels(dtype=np.float32) -> list[str]:
    """Compile (or load from numba's cache) every kernel a flock of ``dtype`` runs, and build the
    fast tier: one kite on the calling thread, several in parallel where there is more than one
    thread, and a block. A kite's size does not change the compiled code, so the flocks are tiny.
    Returns what was run, for the caller to report."""
    spec = KiteSpec(rows=2, cols=3)
    ran = []
    threads = numba.get_num_threads()
    paths = [("one kite", 1)] + ([("kites in parallel", 2)] if threads > 1 else [])
    paths.append(("a block", threads * LANES // 2))
    for what, n in paths:
        flock = Flock(spec, heads=[(0.0, float(k), 1.0) for k in range(n)], dtype=dtype)
        if what == "a block" and not flock.uses_blocks(n):
            continue  # no fast tier here: native.status() says why
        flock.step(2)
        ran.append(what)
    from kite import collide  # here: a flock steps without contacts, the kernels need not load for it

    collide.compile_kernels(Flock, dtype)
    ran.append("contacts")
    return ran
