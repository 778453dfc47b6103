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
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from kite import codec
from kite.scene import Scene, SceneError, SceneKite, parse_scene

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
    try:
        text = "\n".join(
            [
                "[scene]",
                *_lines(settings),
                "[kite]",
                *_lines(kite_defaults),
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
