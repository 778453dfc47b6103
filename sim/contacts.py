"""Contacts between workers: a worker's kites touching kites that other workers fly (the scene's
``[collisions] mode``, "async" or "sync"; kite/collide.py does the touching).

    neighbours = Neighbours("w1", "sync", fleet)
    neighbours.open(session)
    remote = neighbours.before_frame(stop)      # other workers' kites near ours (sync: waits for them)
    fleet.step(remote)
    neighbours.after_frame()                    # our boxes to all, our near kites' states to whom they are near
    neighbours.close()

On the network (kite.keys, kite.codec):

| key                               | the worker                      | payload       |
|-----------------------------------|---------------------------------|---------------|
| ``kites/contact/<worker>``        | puts every frame                | ContactHeader |
| ``kites/contact/*``               | subscribes                      | ContactHeader |
| ``kites/contact/<worker>/<peer>`` | puts every frame, to near peers | ContactStates |
| ``kites/contact/*/<worker>``      | subscribes                      | ContactStates |

Every frame each worker says where its kites are (a box each) and whom it sends states to; a
worker whose kites' boxes, grown by ``NEAR_M``, meet a peer's sends that peer the states of
just those kites (positions and velocities), so a worker receives only the kites that come near
its own. A peer whose liveliness token goes (its process killed) is forgotten at once, one
silent for ``GONE_S`` (its link cut) then.

- **async**: the worker's kites touch the latest states it received, carried forward by their
  velocities over the time since they were sent (the wall clocks' difference: one host, or hosts
  kept by NTP) and then through the frame, and never waits. The others do not move for it (inverse
  mass 0: one-sided), and the older what it received, the deeper its kites go into theirs: the
  status' ``remote_penetrating`` and the HUD show it.
- **sync** (the paper's synchronous mode): two workers that each send the other states form a
  group; a worker starts frame n + 1 only once every peer of its group has sent its frame n
  (frames counted on the shared clock: the wall clock's frame at the sim clock's start, plus the
  frames flown, so a worker that started later or fell behind is waited for). Both start the
  frame from the same states, and neither knows how the other's kites move in it, so every pair
  in reach gets a plane between its two sides at the frame's start that both workers compute
  alike (kite.collide.resolve_halves: shared by the sides' masses, moving as little as it can
  along its normal), and each keeps its own side behind it: the two cannot cross, however the
  other's kites move. Measured where the states are the same on both workers, at the frame's
  start (``remote_penetrating``). The group flies at the pace of its slowest link: the status'
  ``lockstep_wait_ms`` and the HUD say how long each frame waited. A peer that sends nothing for
  ``GONE_S`` leaves the group (a deadlock is impossible: the wait ends there) and the others fly on.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from kite import codec, keys
from kite.codec import Rejected, Rejections
from kite.collide import Bodies, count_penetrating, grid_of, kite_boxes
from sim.fleet import Fleet
from sim.link import COMMAND_QUEUE, drain

log = logging.getLogger("kites.sim")

NEAR_M = 0.5  # m: boxes grown by this on each side meet: the kites are near (their states are sent)
GONE_S = 1.0  # s without a header from a peer: it has gone (and leaves any group)
WAIT_POLL_S = 0.0005  # s between looks while a sync frame waits for its group
STALE_S = 0.1  # s: sync states older than our frame are carried forward by at most this
KEEP_FRAMES = 4  # sync: a peer's states kept for this many frames back


@dataclass
class Peer:
    header: codec.ContactHeader
    heard: float  # perf_counter when its last header came
    states: codec.ContactStates | None = None  # the newest it sent us
    received: float = 0.0  # perf_counter when they came
    # sync: its last few frames' states by frame, so that a frame starts from the peer's states of
    # that very frame even when the peer is already one ahead (it waited for ours, not we for its)
    by_frame: dict[int, codec.ContactStates] = field(default_factory=dict)


@dataclass
class Tally:
    """What the status reports of the contacts between workers (since the worker started)."""

    frames: int = 0  # frames with other workers' kites near
    penetrating: int = 0  # of those, frames in which a kite of ours was inside one of theirs
    wait_s: float = 0.0  # sync: time frames waited for their group
    waited_frames: int = 0
    left: int = 0  # peers that went silent and were forgotten
    remote_kites: int = 0  # at the last frame
    group: tuple[str, ...] = field(default=())  # sync: the peers the last frame waited for


class Neighbours:
    """The other workers whose kites come near ours; see the module docstring. On the loop thread."""

    def __init__(self, worker: str, mode: str, fleet: Fleet, fps: float, rejections: Rejections | None = None):
        if mode not in codec.CONTACT_MODES:
            raise ValueError(f"mode: must be one of {', '.join(codec.CONTACT_MODES)}, got {mode!r}")
        self.worker = worker
        self.mode = mode
        self.fleet = fleet
        self.fps = float(fps)
        self.rejections = rejections or Rejections(log)
        self.peers: dict[str, Peer] = {}
        self.tally = Tally()
        self.n = 0  # our frame counter (the headers')
        self.sent_to: tuple[str, ...] = ()  # whom the last frame's states went to
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._before: list[np.ndarray] = []  # our sets' positions at the last frame, to tell a crossing
        self._remote: list[Bodies] = []  # the other workers' kites this frame touched
        self._remote_start: list[np.ndarray] = []  # their positions at the frame's start (Fleet.step carries them on)
        self._sync_own: list[np.ndarray] = []  # sync: our sets' positions at the last frame's start
        self._sync_remote: dict[tuple[str, str], np.ndarray] = {}  # sync: theirs then, by (worker, kite)

    # -- the session -------------------------------------------------------------------------

    def open(self, session: zenoh.Session) -> None:
        ring = zenoh.handlers.RingChannel
        self._session = session
        self._header = session.declare_publisher(keys.contact(self.worker))
        self._headers = session.declare_subscriber(keys.CONTACTS_ALL, ring(COMMAND_QUEUE))
        self._states = session.declare_subscriber(keys.contact_states_to(self.worker), ring(COMMAND_QUEUE))
        # A worker that goes (its process killed: the router drops its token within milliseconds) is
        # forgotten at once, not after GONE_S.
        self._alive = session.liveliness().declare_subscriber(keys.ALIVE_SIMS, ring(COMMAND_QUEUE))

    def close(self) -> None:
        if self._session is None:
            return
        for entity in (self._alive, self._header, self._headers, self._states, *self._publishers.values()):
            entity.undeclare()
        self._publishers.clear()
        self._session = None

    # -- each frame --------------------------------------------------------------------------

    def before_frame(self, stop: threading.Event | None = None) -> list[Bodies]:
        """The other workers' kites near ours, for ``Fleet.step``: in sync, once every peer of the
        group has sent the frame we wait for (at most GONE_S)."""
        self._take()
        now = time.perf_counter()
        if self.mode == "sync":
            group = [name for name, p in self.peers.items() if self.worker in p.header.near and name in self.sent_to]
            self.tally.group = tuple(sorted(group))
            if group:
                t0 = now
                frame = self.frame()
                while not all(self._caught_up(self.peers[g], frame) for g in group if g in self.peers):
                    if time.perf_counter() - t0 >= GONE_S or (stop is not None and stop.is_set()):
                        break
                    time.sleep(WAIT_POLL_S)
                    self._take()
                now = time.perf_counter()
                self.tally.wait_s += now - t0
                self.tally.waited_frames += 1
        remote, names = [], []
        owner = 0
        frame = self.frame()
        for peer in self.peers.values():
            st = peer.states
            if st is None or now - peer.received > GONE_S:
                continue
            if self.mode == "sync":
                st = peer.by_frame.get(frame, st)  # the states of our frame, not a newer one
            owner += 1
            # async: carried forward over the time since they were sent; sync: over the frames theirs
            # is behind ours (none in lockstep; a frame the wait gave up on, or one before the group
            # formed, is not taken for ours), at most STALE_S (a straight line is no kite's path)
            if self.mode == "async":
                lead = max(0.0, time.time() - st.time)
            else:
                lead = min(max(0.0, (self.frame() - st.n) / self.fps), STALE_S)
            for g in st.groups:
                inv = np.full(g.rows * g.cols, g.inv_mass)
                inv[list(g.pinned)] = 0.0
                x = g.x.astype(np.float32) + np.float32(lead) * g.v
                tris, grid = _triangles(g.rows, g.cols), grid_of(g.rows, g.cols)
                # never moved here (async: one-sided; sync: their worker keeps its side of each
                # pair's plane, kite.collide.resolve_halves)
                remote.append(Bodies(x, g.v.astype(np.float32), inv, tris, grid, g.thickness, False, owner, None,
                                     shared=self.mode == "sync"))  # fmt: skip
                names.append((peer.header.worker, g.kites))
        self.tally.remote_kites = sum(b.x.shape[0] for b in remote)
        if self.mode == "sync":
            self._measure_sync(remote, names)
        self._remote = remote
        self._remote_start = [b.x.copy() for b in remote]
        return remote

    def _measure_sync(self, remote: list[Bodies], names: list) -> None:
        """sync's measure, at the frame's start: our kites and theirs as both workers have them now
        (the states the lockstep waited for), and whether a point went through a face since the
        last frame's start. A kite of theirs not sent then is only looked at now."""
        own = [Bodies.of_flock(b.flock) for b in self.fleet.batches if b.flock.n_kites]
        then_own = self._sync_own
        self._sync_own = [b.x.copy() for b in own]
        before = self._sync_remote
        self._sync_remote = {}
        for body, (worker, kites) in zip(remote, names, strict=True):
            for k, name in enumerate(kites):
                self._sync_remote[(worker, name)] = body.x[k].copy()
        if not remote:
            return
        self.tally.frames += 1
        if len(then_own) != len(own) or any(a.shape != b.x.shape for a, b in zip(then_own, own, strict=True)):
            then_own = [b.x for b in own]  # a kite came or went: no crossing told on ours this frame
        then_remote = []
        for body, (worker, kites) in zip(remote, names, strict=True):
            then_remote.append(np.stack([before.get((worker, name), body.x[k]) for k, name in enumerate(kites)]))
        if count_penetrating(own + remote, then_own + then_remote, cross_only=True):
            self.tally.penetrating += 1

    def after_frame(self) -> None:
        """Measure (our kites inside theirs?), then say where our kites are, and send the states of
        those near each peer to it."""
        own = [Bodies.of_flock(b.flock) for b in self.fleet.batches if b.flock.n_kites]
        if self._remote and self.mode == "async":  # sync measures at the frame's start (_measure_sync)
            self.tally.frames += 1
            same = len(self._before) == len(own)
            if same and all(a.shape == b.x.shape for a, b in zip(self._before, own, strict=True)):
                # Theirs at the frame's start, not as carried to its end: a crossing is told by both
                # sides' motion through the frame (held still, a sheet moving with ours seems crossed).
                then = self._before + self._remote_start
                if count_penetrating(own + self._remote, then, cross_only=True):
                    self.tally.penetrating += 1
        self._before = [b.x.copy() for b in own]
        if self._session is None:
            return
        names, boxes, groups = self._boxes()
        stamp = time.time()
        near_to = []
        for name, peer in list(self.peers.items()):
            if time.perf_counter() - peer.heard > GONE_S:
                self._forget(name, f"nothing from it for {GONE_S:g} s")
                continue
            theirs = peer.header.boxes
            if not len(theirs) or not len(boxes):
                continue
            near = _near(boxes, theirs, NEAR_M)
            if near.any():
                near_to.append((name, near))
        self.n += 1
        self.sent_to = tuple(n for n, _ in near_to)
        self._header.put(codec.encode_contact_header(self.worker, self.mode, self.n, stamp, names, boxes,
                                                     self.sent_to))  # fmt: skip
        for name, near in near_to:
            payload = codec.encode_contact_states(self.worker, self.frame(), stamp, _states(groups, near))
            pub = self._publishers.get(name)
            if pub is None:
                congestion = zenoh.CongestionControl.BLOCK if self.mode == "sync" else zenoh.CongestionControl.DROP
                pub = self._publishers[name] = self._session.declare_publisher(
                    keys.contact_states(self.worker, name), reliability=zenoh.Reliability.RELIABLE,
                    congestion_control=congestion,
                )  # fmt: skip
            pub.put(payload)

    # -- what came -------------------------------------------------------------------------

    def _take(self) -> None:
        now = time.perf_counter()
        for sample in drain(self._headers):
            self._guarded(keys.CONTACTS_ALL, self._on_header, sample, now)
        for sample in drain(self._states):
            self._guarded(keys.contact_states_to(self.worker), self._on_states, sample, now)
        for sample in drain(self._alive):
            self._guarded(keys.ALIVE_SIMS, self._on_alive, sample, now)

    def _on_alive(self, sample: zenoh.Sample, _now: float) -> None:
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        self._forget(_key_names(sample, keys.parse_alive_sim), "its token went")

    def _forget(self, name: str, why: str) -> None:
        if self.peers.pop(name, None) is not None:
            self.tally.left += 1
            log.info("%s: forgot %s (%s); it leaves any group", self.worker, name, why)

    def _guarded(self, key, handle, sample, now) -> None:
        try:
            handle(sample, now)
        except Rejected as e:
            self.rejections.add(key, e)

    def _on_header(self, sample: zenoh.Sample, now: float) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        sender = _key_names(sample, keys.parse_contact)
        if sender == self.worker:
            return
        header = codec.decode_contact_header(sample.payload.to_bytes())
        if header.worker != sender:
            raise Rejected("field:worker", f"{header.worker!r} on {sender!r}'s key")
        peer = self.peers.get(sender)
        if peer is None:
            self.peers[sender] = Peer(header, now)
        else:
            peer.header, peer.heard = header, now

    def _on_states(self, sample: zenoh.Sample, now: float) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        sender, _ = _key_names(sample, keys.parse_contact_states)
        states = codec.decode_contact_states(sample.payload.to_bytes())
        peer = self.peers.get(sender)
        if peer is None:  # states before its first header: it is heard
            return
        if peer.states is None or states.n > peer.states.n:
            peer.states, peer.received = states, now
        peer.by_frame[states.n] = states
        for n in [n for n in peer.by_frame if n < states.n - KEEP_FRAMES]:
            del peer.by_frame[n]

    def frame(self) -> int:
        """Our frame on the shared clock: the wall clock's frame when the sim clock started plus the
        frames flown (``Fleet.wave_epoch``: workers on different hosts count alike)."""
        return round((self.fleet.wave_epoch + self.fleet.sim_time) * self.fps)

    @staticmethod
    def _caught_up(peer: Peer, frame: int) -> bool:
        """The peer has sent its states of ``frame`` (or a later one): our next frame may start."""
        return peer.states is not None and peer.states.n >= frame

    # -- our kites -------------------------------------------------------------------------

    def _boxes(self):
        """Our kites' names, boxes (K, 6) and their flocks' states, flock by flock."""
        names, boxes, groups = [], [], []
        for batch in self.fleet.batches:
            flock = batch.flock
            if not flock.n_kites:
                continue
            b = np.empty((flock.n_kites, 6))
            kite_boxes(flock._x, b)
            names += batch.names
            boxes.append(b)
            groups.append((batch, len(names) - len(batch.names)))
        return names, (np.concatenate(boxes) if boxes else np.zeros((0, 6))), groups


def _key_names(sample: zenoh.Sample, parse):
    """The names ``parse`` (a kite.keys parser) reads from the sample's key; Rejected("key") if it cannot."""
    try:
        return parse(str(sample.key_expr))
    except keys.BadKey as e:
        raise Rejected("key", str(e)) from None


def _near(ours: np.ndarray, theirs: np.ndarray, grow: float) -> np.ndarray:
    """(K,) bool: which of our boxes, grown by ``grow``, meet one of theirs, grown by as much."""
    lo, hi = ours[:, None, :3] - 2 * grow, ours[:, None, 3:] + 2 * grow
    return np.any(np.all((lo <= theirs[None, :, 3:]) & (theirs[None, :, :3] <= hi), axis=2), axis=1)


def _states(groups, near: np.ndarray) -> list[codec.ContactGroup]:
    out = []
    for batch, first in groups:
        flock = batch.flock
        mine = np.flatnonzero(near[first : first + flock.n_kites])
        if not len(mine):
            continue
        spec = flock.spec
        pinned = tuple(int(i) for i in flock.topology.pinned)
        out.append(codec.ContactGroup(
            spec.rows, spec.cols, spec.thickness, 1.0 / spec.mass_per_point, pinned,
            tuple(batch.names[k] for k in mine), flock._x[mine].astype(np.float32), flock._v[mine].astype(np.float32),
        ))  # fmt: skip
    return out


_TRIS: dict[tuple[int, int], np.ndarray] = {}


def _triangles(rows: int, cols: int) -> np.ndarray:
    t = _TRIS.get((rows, cols))
    if t is None:
        from kite.spec import KiteSpec
        from kite.topology import build_topology

        t = _TRIS[(rows, cols)] = build_topology(KiteSpec(rows=rows, cols=cols)).triangles
    return t
