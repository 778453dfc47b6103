"""A worker's scene entries (``kites/scene/<kite>``, stored by the router): what a viewer needs to build a
kite's mesh before its first frame.

An entry is a map: ``kite``, ``worker``, ``site``, ``head`` (m), ``heading`` (rad), ``imagery``,
``spec`` (every KiteSpec field), and the world the kite flies in, its scene's ``planes`` and ``water``
(for a display to draw the floor and the sea). It is put when the kite starts to fly and again after every
reconnection (a router may have restarted empty); an imagery change is put at once, head moves
at most every status period (``moved`` marks, ``flush`` puts). A clean stop deletes every entry,
so stopped kites do not linger in the store; a killed worker cannot, which is why an entry names
its worker: a viewer pairs it with the worker's liveliness token.
"""

from __future__ import annotations

import dataclasses

import zenoh

from kite import codec, keys
from sim.fleet import Fleet


class SceneEntries:
    """The entries of ``fleet``'s kites; puts and deletes go out only while ``session`` is set (the worker flies)."""

    def __init__(self, worker: str, fleet: Fleet):
        self.worker = worker
        self.fleet = fleet
        self.session: zenoh.Session | None = None
        self._moved: set[str] = set()  # kites whose head moved since their entry was put

    def entry(self, name: str) -> codec.SceneEntry:
        kite = self.fleet.kites[name]
        spec = dataclasses.asdict(kite.batch.flock.spec.replace(imagery=kite.imagery))
        scene = self.fleet.scene
        return codec.SceneEntry(name, self.worker, kite.site, kite.imagery, kite.head, kite.heading, spec,
                                scene.planes, scene.water)  # fmt: skip

    def put(self, name: str) -> None:
        self._moved.discard(name)
        if self.session is not None:
            self.session.put(keys.scene(name), codec.encode_scene_entry(self.entry(name)))

    def put_all(self) -> None:
        for name in self.fleet.kites:
            self.put(name)

    def moved(self, name: str) -> None:
        """``name``'s head moved: its entry goes out at the next ``flush``."""
        self._moved.add(name)

    def flush(self) -> None:
        for name in list(self._moved):
            self.put(name)

    def delete(self, name: str) -> None:
        """``name`` no longer flies here."""
        self._moved.discard(name)
        if self.session is not None:
            self.session.delete(keys.scene(name))

    def delete_all(self) -> None:
        """On a clean stop, while a router is there to hear it."""
        for name in self.fleet.kites:
            self.session.delete(keys.scene(name))
