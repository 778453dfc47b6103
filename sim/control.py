"""Control requests to a worker (``kites/sim/<worker>/control``, a queryable): add or remove a kite.

The query's payload is a versioned msgpack map (``kite.codec.encode_map``)::

    {"v": 1, "op": "add", "kite": {"name": "k-9", "head": [0, 2, 2.5], "heading_deg": 0,
                                   "imagery": "matisse-waves", "site": "Chicago", ...}}
    {"v": 1, "op": "remove", "kite": "k-9"}

and the reply is ``{"v": 1, "ok": true, "error": null}`` or ``{"v": 1, "ok": false,
"error": "<field>: <reason>"}``.

An added kite's table is exactly a scene file's ``[[kites]]`` table (kite.scene): ``name``
and ``head`` required, ``heading_deg``, ``site``, ``preset`` and any KiteSpec field
optional; ``null`` means "the default" (TOML has none). It is validated by the scene
parser itself, on a small scene made of the worker's own ``[scene]`` settings and ``[kite]``
defaults and this one table, so a kite added at run time gets the same spec, defaults and
error messages as one written in the worker's scene file.

``Control`` answers the queries on the loop thread, between frames, like every other command.
One exception: a kite added with a spec no flock has needs a new flock, whose stable dt takes
0.1 to 3 s to work out; that is built on a helper thread (the builder) and handed to the loop,
and the query is answered once the kite flies, so the other kites do not stall meanwhile.

    with Control("w1", scene, kite_defaults, fleet, rejections, fly, remove) as control:
        control.answer(query)      # each query that arrived
        control.finish_builds()    # each frame: the kites whose flock is built fly
    # leaving: queries still waiting are answered (stopping), the builder is shut down
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

from kite import codec, keys
from kite.scene import MAX_KITES, Scene, SceneError, SceneKite, parse_scene

if TYPE_CHECKING:
    import zenoh

    from kite.flock import Flock
    from sim.fleet import Fleet

log = logging.getLogger("kites.sim")

OPS = ("add", "remove")


@dataclass(frozen=True)
class AddKite:
    kite: SceneKite


@dataclass(frozen=True)
class RemoveKite:
    name: str


def decode_control(payload, scene: Scene, kite_defaults: dict | None = None) -> AddKite | RemoveKite:
    """A validated request; raises ``codec.Rejected``. ``kite_defaults``: the scene file's raw ``[kite]`` table."""
    d = codec.decode_map(payload, (codec.VERSION,))
    op = d.get("op")
    if op not in OPS:
        raise codec.Rejected("field:op", f"must be one of {', '.join(OPS)}, got {str(op)[:40]!r}")
    if op == "remove":
        name = d.get("kite")
        if not isinstance(name, str):
            raise codec.Rejected("field:kite", f"remove needs a kite name, got {type(name).__name__}")
        return RemoveKite(name)
    table = d.get("kite")
    if not isinstance(table, dict):
        raise codec.Rejected("field:kite", f"add needs a kite table, got {type(table).__name__}")
    return AddKite(parse_kite(table, scene, kite_defaults or {}))


def parse_kite(table: dict, scene: Scene, kite_defaults: dict) -> SceneKite:
    """One ``[[kites]]`` table validated as part of ``scene``; raises ``codec.Rejected("spec", ...)``."""
    settings = {"integrator": scene.integrator, "dt": scene.dt, "dtype": scene.dtype}
    planes = []  # the scene's, so that a kite released through one is refused as a scene file's would be
    for plane in scene.planes:
        point = [float(c) * plane.offset for c in plane.normal]
        planes += ["[[planes]]", *_lines({"point": point, "normal": list(plane.normal), "friction": plane.friction})]
    try:
        text = "\n".join(
            [
                "[scene]",
                *_lines(settings),
                "[kite]",
                *_lines(kite_defaults),
                *planes,
                "[[kites]]",
                *_lines(table),
            ]
        )
    except _NotToml as e:
        raise codec.Rejected("spec", str(e)) from None
    except RecursionError:
        raise codec.Rejected("spec", "lists nested too deeply") from None
    try:
        parsed = parse_scene(text, "control")
    except SceneError as e:
        raise codec.Rejected("spec", f"{e.key.replace('kites[0]', 'kite', 1)}: {e.reason}") from None
    return parsed.kites[0]


class _NotToml(ValueError):
    pass


def _lines(table: dict) -> list[str]:
    return [f"{json.dumps(str(k))} = {_toml(v, k)}" for k, v in table.items() if v is not None]


def _toml(value, key) -> str:
    """``value`` as a TOML value; JSON's string escapes are TOML's. Non-finite numbers pass for the parser to refuse."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v, key) for v in value) + "]"
    raise _NotToml(f"kite.{str(key)[:40]}: must be a number, string, boolean or list, got {type(value).__name__}")


@dataclass
class _Building:
    """A kite waiting for a flock of its own, built on the builder thread; its query is answered when it flies."""

    kite: SceneKite
    query: zenoh.Query
    flock: Future


class Control:
    """Answers a worker's control queries; see the module docstring.

    ``fly(kite, flock)`` flies a kite (in ``flock``, new, or in the fleet's flock of its spec when
    None); ``remove(name)`` stops one (``codec.Rejected`` if it does not fly).
    """

    def __init__(
        self,
        worker: str,
        scene: Scene,
        kite_defaults: dict,
        fleet: Fleet,
        rejections: codec.Rejections,
        fly: Callable[[SceneKite, Flock | None], None],
        remove: Callable[[str], None],
    ):
        self.worker = worker
        self.key = keys.control(worker)
        self.scene = scene
        self.kite_defaults = kite_defaults
        self.fleet = fleet
        self.rejections = rejections
        self._fly = fly
        self._remove = remove
        self._building: list[_Building] = []
        self._builder: ThreadPoolExecutor | None = None

    def __enter__(self) -> Control:
        self._builder = ThreadPoolExecutor(1, thread_name_prefix=f"{self.worker}-flocks")
        return self

    def __exit__(self, *_exc) -> None:
        """Answer every query still waiting (before the session closes), then wait for the builder."""
        try:
            for building in self._building:
                building.flock.cancel()
                self._reply(building.query, "stopping: the worker is shutting down")
                building.query.drop()
            self._building.clear()
        finally:
            self._builder.shutdown(wait=True)
            self._builder = None

    def check_new(self, sk: SceneKite) -> None:
        """Rejected unless ``sk`` may fly here: a new name, and room for it."""
        if sk.name in self.fleet.kites or any(b.kite.name == sk.name for b in self._building):
            raise codec.Rejected("duplicate-kite", f"{sk.name} already flies here")
        if len(self.fleet.kites) + len(self._building) >= MAX_KITES:
            raise codec.Rejected("too-many-kites", f"a worker flies at most {MAX_KITES}")

    def answer(self, query: zenoh.Query) -> None:
        """Answer one control query, or leave it waiting for a flock being built (``finish_builds``)."""
        if not self._handle(query):
            query.drop()  # answered; a deferred one is dropped once its flock is built

    def finish_builds(self) -> None:
        """Fly the kites whose flock is built, and answer their queries."""
        for building in [b for b in self._building if b.flock.done()]:
            self._building.remove(building)
            error = None
            try:
                flock = building.flock.result()
                self._fly(building.kite, None if self.fleet.batch_for(building.kite.spec) else flock)
            except Exception as e:  # the spec passed the scene parser: a failure here is a bug
                log.exception("%s: building a flock for %s failed", self.worker, building.kite.name)
                self.rejections.add(self.key, codec.Rejected("internal", type(e).__name__))
                error = f"internal: {type(e).__name__}"
            self._reply(building.query, error)
            building.query.drop()

    def _handle(self, query: zenoh.Query) -> bool:
        """Answer ``query``; True if the answer waits for a flock being built."""
        error = None
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = decode_control(payload, self.scene, self.kite_defaults)
            if isinstance(request, AddKite):
                if self._add_or_build(request.kite, query):
                    return True
            else:
                self._remove(request.name)
        except codec.Rejected as e:
            self.rejections.add(self.key, e)
            error = str(e)
        except Exception as e:
            log.exception("%s: a control request failed", self.worker)
            self.rejections.add(self.key, codec.Rejected("internal", type(e).__name__))
            error = f"internal: {type(e).__name__}"
        self._reply(query, error)
        return False

    def _add_or_build(self, sk: SceneKite, query: zenoh.Query) -> bool:
        """Fly ``sk`` at once if a flock of its spec flies; else build one off the loop thread (True)."""
        self.check_new(sk)
        if self.fleet.batch_for(sk.spec) is not None:
            self._fly(sk, None)
            return False
        self._building.append(_Building(sk, query, self._builder.submit(self.fleet.new_flock, sk)))
        return True

    def _reply(self, query: zenoh.Query, error: str | None) -> None:
        query.reply(self.key, codec.encode_map({"ok": error is None, "error": error}))
