"""Malformed payloads for every key Kites listens on, as hypothesis strategies.

Each payload kind (``KINDS``) has one good payload, built by its own encoder, and the fields
that docs/wire.md gives it. The strategies break that payload in the ways the wire can:

- ``garbage``: random bytes; ``truncated``: the good payload cut short (msgpack that ends early);
- ``not_a_map``: msgpack of something else (a number, a string, a list, bytes);
- ``bad_version``: ``v`` missing or anything but the integer 1 (1.0, true, 2, -1, "1", nil);
- ``bad_field``: one field of the good payload replaced by a value that no receiver may accept
  for it: NaN and infinities, out-of-range numbers, wrong types, vectors of the wrong length or
  with a NaN in them, huge arrays, names that are not one key chunk, byte blobs of the wrong size;
- ``missing_field``: a required field left out.

``must_reject(kind)`` draws from all of them: each must be refused by the kind's decoder.
``anything(kind)`` adds arbitrary nested msgpack with the kind's field names, which a decoder
may accept or refuse, but only by raising ``Rejected``.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
from hypothesis import strategies as st

from kite import codec

NAN, INF = math.nan, math.inf
_int = st.integers(-(2**63), 2**63 - 1)  # what msgpack can carry


def _packb(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def _map(payload: bytes) -> dict:
    return msgpack.unpackb(payload, raw=False)


_GRID = [[0.01 * c, 0.0, 2.5 - 0.001 * r] for r in range(2) for c in range(3)]
# A worker's status as `kites sim` sends it, for tests that need one to send or to break.
STATUS = codec.Status(
    worker="w", site="Here", t=12.5, t_send=1.7e9, kites=("kite-1",), dt=0.0005, integrator="verlet", fps=60.0,
    encoding="dpcm8", segments=1, steps_per_s=2000.0, kite_steps_per_s=2000.0, realtime_factor=1.0,
    step_cost_ms=0.3, publish_cost_ms=0.05, frame_budget_ms=16.7, load=0.02, lag_s=0.0, lag_max_s=0.001,
    behind=False, dropped_s=0.0, guard_events=1, unrecovered=0, guard={"kite-1": codec.GuardCount(1, 0)},
    frames_sent=750, anchors=0, kites_added=0, kites_removed=0, wind=(1.0, 2.0, 0.0), wind_applied=2,
    wind_latency_ms=codec.WindLatency(0.2, 0.4, 0.4, 2), connected=True, reconnects=0,
    rejected={"kites/wind": {"range:velocity": 1}}, rejected_total=1, frame_rates=codec.FrameRates(60.0, 4.0, 10.0),
    rest_speed=0.01, cameras=("v1-0",), kites_unseen=0, kites_at_rest=0, frames_skipped=3, kites_asleep=0,
)  # fmt: skip
# A viewer's status as `kites viewer` sends it.
DISPLAY_STATUS = codec.DisplayStatus(
    viewer="v", t_send=1.7e9, uptime_s=12.0, final=False, viser="1.1.1", frame_versions=(1, 2), kites=1, meshes=3,
    kites_seen=1, workers={"w": codec.WorkerDrawn(1, "Here")}, draws=700, draw_hz=60.0, tick_hz=60.0,
    decode_load=0.01, draw_load=0.02, clients=1, client_names=("v-0",), clients_dropped=0, frames_received=720,
    frames_decoded=700, reception=codec.Reception(180, 60.0, 0.4, 0.0, 1.2, 0, 180),
    rejected={"kites/wind": {"range:velocity": 1}}, rejected_total=1, wind=(1.0, 2.0, 0.0),
)  # fmt: skip


def _good_batch() -> bytes:
    """A batch of one kite coded against its frame before (no escapes): a receiver that joins decodes
    none of it but checks all of it."""
    encoder = codec.StreamEncoder("w", 2, 3)
    grid = np.asarray(_GRID, np.float32)[None]
    encoder.encode(grid, np.arange(1), ["kite-1"], [6], 1.5 - 1 / 60, 1.7e9 - 1 / 60, 1.7e9 - 1)
    return encoder.encode(grid + 0.002, np.arange(1), ["kite-1"], [7], 1.5, 1.7e9, 1.7e9 - 1)[0]


GOOD = {
    "wind": codec.encode_wind((1.0, 2.0, 0.0), "fuzz", 1.7e9),
    "batch": _good_batch(),
    "frame": codec.encode_frame("w", "kite-1", 7, 1.5, 1.7e9, 2, 3, _GRID, wind_time=1.7e9 - 1),
    "frame-f32": codec.encode_frame("w", "kite-1", 7, 1.5, 1.7e9, 2, 3, _GRID, "f32", wind_time=1.7e9 - 1),
    "anchor": codec.encode_anchor((0.0, 1.0, 2.5), 0.3, "fuzz", 1.7e9),
    "imagery": codec.encode_imagery("matisse-bands"),
    "status": codec.encode_status(STATUS),
    "display-status": codec.encode_display_status(DISPLAY_STATUS),
    "camera": codec.encode_camera((1.0, 2.0, 1.7), (1.0, 0.0, 0.0, 0.0), 1.0, (0.0, 0.0, 1.5), 1.7e9),
    "head": codec.encode_head((0.2, -0.1, 1.7), (1.0, 0.0, 0.0, 0.0), "fuzz", 1.7e9),
    "control": codec.encode_map({"op": "add", "kite": {"name": "fuzz-1", "head": [0.0, 0.0, 2.5]}}),
    "scene": codec.encode_map(
        {
            "kite": "kite-1",
            "worker": "w",
            "site": "Here",
            "head": [0.0, 0.0, 2.5],
            "imagery": "matisse-bands",
            "spec": {"rows": 2, "cols": 3},
        }
    ),
}
KINDS = tuple(GOOD)

# What each field is (docs/wire.md); ``?`` marks an optional field (absent or nil is fine).
NUMBER, INT, NAME, TEXT, BLOB = "number", "int", "name", "text", "bytes"
_FRAME_HEAD = {"worker": NAME, "kite": NAME, "seq": "int:0", "t_sim": "number:0:1e12", "t_send": "number:0:1e11",
               "wind_time": "number?:0:1e11", "rows": "rows", "cols": "cols", "enc": "enc"}  # fmt: skip
FIELDS: dict[str, dict[str, str]] = {
    "wind": {"velocity": "vector3:100", "origin": "text?", "time": "number?:0:1e11"},
    "frame": {**_FRAME_HEAD, "q": "number:1e-6:1", "origin": "vector3:1e4", "res": "blob", "ext": "ext"},
    "frame-f32": {**_FRAME_HEAD, "pos": "blob"},
    "batch": {
        "worker": NAME,
        "t_sim": "number:0:1e12",
        "t_send": "number:0:1e11",
        "wind_time": "number?:0:1e11",
        "rows": "rows",
        "cols": "cols",
        "enc": "enc",
        "q": "number:1e-6:1",
        "kites": "names",
        "seq": "seqs",
        "key_every": "int",
        "zres": "blob",
        "ext": "ext",
    },  # fmt: skip
    "anchor": {"head": "vector3:1000", "heading": "number?:-1e3:1e3", "origin": "text?", "time": "number?:0:1e11"},
    "imagery": {"imagery": NAME},
    "status": {
        "worker": NAME,
        "site": TEXT,
        "kites": "names",
        "t": "number:0:1e12",
        "t_send": "number:0:1e11",
        "dt": "number:0:10",
        "fps": "number:0:1000",
        "encoding": "enc",
        "segments": "segments",
        "steps_per_s": "number:0:1e12",
        "lag_s": "number:0:1e12",
        "load": "number:0:1e12",
        "behind": "bool",
        "frames_sent": "count",
        "wind": "vector3:100",
        "cameras": "names",
        "guard": "map",
        "wind_latency_ms": "map",
        "frame_rates": "map",
        "rejected": "map",
    },
    "display-status": {
        "viewer": NAME,
        "t_send": "number:0:1e11",
        "uptime_s": "number:0:1e12",
        "final": "bool",
        "viser": TEXT,
        "frame_versions": "versions",
        "kites": "count",
        "meshes": "count",
        "draws": "count",
        "draw_hz": "number:0:1e12",
        "decode_load": "number:0:1e12",
        "clients": "count",
        "client_names": "names",
        "frames_received": "count",
        "workers": "map",
        "reception": "map",
        "rejected": "map",
        "wind": "vector3:100",
    },
    "camera": {
        "position": "vector3:1e4",
        "wxyz": "quaternion",
        "fov": "number:1e-3:3.1416",
        "look_at": "vector3:1e4",
        "time": "number?:0:1e11",
    },
    "head": {
        "position": "vector3:1e3",
        "wxyz": "quaternion",
        "origin": "text?",
        "time": "number?:0:1e11",
    },
    "control": {"op": "op", "kite": "kite-table"},
    "scene": {
        "worker": "name?",
        "head": "vector3?:inf",
        "spec": "spec",
        "site": "text?",
        "imagery": "text?",
        "planes": "planes?",
        "water": "water?",
    },
}

_not_number = st.one_of(st.text(max_size=8), st.binary(max_size=8), st.lists(_int, max_size=3),
                        st.dictionaries(st.text(max_size=3), _int, max_size=2), st.just(True))  # fmt: skip
_non_finite = st.sampled_from([NAN, INF, -INF])


def _bad_number(spec: str):
    parts = spec.split(":")
    lo, hi = float(parts[1]), float(parts[2])
    out = [_non_finite, _not_number, st.floats(min_value=hi, exclude_min=True, allow_infinity=False)]
    if lo > -1e300:
        out.append(st.floats(max_value=lo, exclude_max=True, allow_infinity=False))
    if not spec.split(":")[0].endswith("?"):
        out.append(st.none())
    return st.one_of(*out)


def _bad_vector(n: int, limit: float, optional: bool):
    good = st.floats(-1.0, 1.0)
    wrong_length = st.lists(good, max_size=8).filter(lambda v: len(v) != n)
    with_bad = st.tuples(st.lists(good, min_size=n - 1, max_size=n - 1), st.one_of(_non_finite, _not_number),
                         st.integers(0, n - 1)).map(lambda t: t[0][: t[2]] + [t[1]] + t[0][t[2]:])  # fmt: skip
    out = [wrong_length, with_bad, _not_number.filter(lambda v: not isinstance(v, list)),
           st.integers(1000, 100_000).map(lambda size: [0.0] * size)]  # huge arrays  # fmt: skip
    if math.isfinite(limit):
        out.append(st.floats(min_value=limit, exclude_min=True, allow_infinity=False).map(lambda x: [0.0, x, 0.0][:n]))
    if not optional:
        out.append(st.none())
    return st.one_of(*out)


_bad_name = st.one_of(
    st.text(max_size=80).filter(lambda s: not codec.NAME_PATTERN.fullmatch(s)),
    st.text(alphabet="ab-_09", min_size=65, max_size=100),
    _int,
    st.binary(max_size=8),
    st.lists(st.text(max_size=3), max_size=2),
)


def bad_value(kind: str, field: str):
    """Values that no receiver may accept for ``field`` of ``kind``."""
    spec = FIELDS[kind][field]
    base = spec.split(":")[0]
    optional = base.endswith("?")
    base = base.rstrip("?")
    if base == NUMBER:
        return _bad_number(spec)
    if base == "int":  # seq
        return st.one_of(st.integers(-(2**63), -1), st.floats(allow_nan=True), _not_number, st.none())
    if base in ("rows", "cols"):
        small = 1 if base == "rows" else 2
        return st.one_of(st.integers(-(2**40), small), st.integers(3, 2**40).filter(lambda v: v not in (2, 3)),
                         st.floats(), _not_number, st.none())  # fmt: skip
    if base == "vector3":
        return _bad_vector(3, float(spec.split(":")[1]), optional)
    if base == "quaternion":
        return st.one_of(_bad_vector(4, 1.01, False), st.floats(0.0, 0.9).map(lambda w: [w, 0.0, 0.0, 0.0]))
    if base == NAME:
        return st.one_of(_bad_name, st.none()) if not optional else _bad_name.filter(lambda v: v != "")
    if base == TEXT:
        return st.one_of(st.text(min_size=201, max_size=300), _int, st.binary(max_size=4), st.lists(st.none()))
    if base == "enc":
        return st.one_of(st.text(max_size=10).filter(lambda s: s not in codec.ENCODINGS), _not_number, st.none())
    if base == "blob":  # res, pos: rows * cols * 3 (dpcm8) or 12 per point (f32)
        sizes = st.integers(19, 100).filter(lambda n: n != 72)  # 18 and 72 bytes: the right sizes
        return st.one_of(st.binary(max_size=17), sizes.map(bytes), st.just(bytes(1 << 20)), st.text(max_size=4),
                         st.none())  # fmt: skip
    if base == "ext":
        return st.one_of(st.binary(min_size=1, max_size=15).filter(lambda b: len(b) % 4), st.just(b"\0" * 4),
                         st.text(max_size=4), st.none())  # fmt: skip
    if base == "count":
        return st.one_of(st.integers(-(2**63), -1), st.floats(), _not_number.filter(lambda v: not isinstance(v, int)),
                         st.none())  # fmt: skip
    if base == "segments":
        return st.one_of(st.integers(-(2**40), 0), st.integers(codec.MAX_SEGMENTS + 1, 2**40), st.floats(), st.none())
    if base == "bool":
        return st.one_of(st.integers(0, 1), st.floats(), st.text(max_size=4), st.none())
    if base == "versions":  # frame versions: 1 to MAX_VERSIONS positive integers
        return st.one_of(_not_number.filter(lambda v: not isinstance(v, list)), st.none(), st.just([]),
                         st.lists(st.one_of(st.integers(-(2**40), 0), st.floats(), st.text(max_size=3)), min_size=1,
                                  max_size=3), st.just([1] * (codec.MAX_VERSIONS + 1)))  # fmt: skip
    if base == "seqs":  # one int >= 0 per kite
        return st.one_of(_not_number.filter(lambda v: not isinstance(v, list)), st.none(), st.just([7, 7]),
                         st.lists(st.one_of(st.integers(-(2**40), -1), st.floats(), st.text(max_size=3)), min_size=1,
                                  max_size=1))  # fmt: skip
    if base == "names":
        return st.one_of(_not_number.filter(lambda v: not isinstance(v, list)), st.none(),
                         st.lists(_bad_name, min_size=1, max_size=3))  # fmt: skip
    if base == "map":  # a nested record: anything but a map, or one with its fields broken
        return st.one_of(
            _not_number.filter(lambda v: not isinstance(v, dict)),
            st.none(),
            st.just({"events": -1, "unrecovered": 0, "p50": math.nan, "full": 0.0, "kites/wind": 3}),
        )
    if base == "op":
        return st.one_of(st.text(max_size=8).filter(lambda s: s not in ("add", "remove")), _int, st.none())
    if base == "kite-table":  # an add with a kite table the scene parser refuses
        return st.one_of(
            _not_number.filter(lambda v: not isinstance(v, dict)),
            st.none(),
            st.fixed_dictionaries({"name": _bad_name, "head": st.just([0.0, 0.0, 2.5])}),
            st.fixed_dictionaries({"name": st.just("fuzz-1"), "head": _bad_vector(3, math.inf, False)}),
            st.fixed_dictionaries({"name": st.just("fuzz-1"), "head": st.just([0.0, 0.0, 2.5]),
                                   "rows": st.one_of(st.integers(-(2**63), 1), _not_number, _non_finite)}),
            st.fixed_dictionaries({"name": st.just("fuzz-1"), "head": st.just([0.0, 0.0, 2.5]),
                                   "k_structural": st.one_of(_non_finite, st.floats(max_value=0), _not_number)}),
            st.text(alphabet="xyz", min_size=1, max_size=5).map(  # an unknown key
                lambda key: {"name": "fuzz-1", "head": [0.0, 0.0, 2.5], key: 1}),
        )  # fmt: skip
    if base == "spec":
        return st.one_of(_not_number.filter(lambda v: v and not isinstance(v, dict)),  # a falsy spec means none
                         st.fixed_dictionaries({"rows": st.one_of(st.floats(), st.text(max_size=3)),
                                                "cols": st.integers(2, 50)}))  # fmt: skip
    if base == "planes":  # [[nx, ny, nz, offset, friction], ...], at most 6, the normal a unit vector
        row = [0.0, 0.0, 1.0, 0.0, 0.5]
        return st.one_of(
            _not_number.filter(lambda v: v != []),  # no planes is fine
            st.just([row] * 7),
            st.lists(st.floats(-1.0, 1.0), max_size=8).filter(lambda r: len(r) != 5).map(lambda r: [r]),
            st.tuples(st.integers(0, 4), st.one_of(_non_finite, _not_number)).map(
                lambda t: [row[: t[0]] + [t[1]] + row[t[0] + 1 :]]),
            st.floats(1.01, 1e3).map(lambda n: [[0.0, 0.0, n, 0.0, 0.5]]),  # not a unit normal
            st.floats(10.01, 1e3).map(lambda mu: [[0.0, 0.0, 1.0, 0.0, mu]]),
        )  # fmt: skip
    if base == "water":  # a map of level, density, current, drag, layer, waves: each checked as kite.water does
        sea = {
            "level": 0.0,
            "density": 1000.0,
            "current": [0.2, 0.0, 0.0],
            "drag": 200.0,
            "layer": None,
            "waves": [{"amplitude": 0.05, "wavelength": 3.0, "direction": [1.0, 0.0], "phase": 0.0}],
        }
        scalar = st.one_of(_non_finite, _not_number.filter(lambda v: not isinstance(v, list)), st.floats(1e5, 1e9))
        wave = sea["waves"][0]
        return st.one_of(
            _not_number.filter(lambda v: not isinstance(v, dict)),
            st.sampled_from(["level", "density", "current", "drag", "waves"]).map(
                lambda k: {f: v for f, v in sea.items() if f != k}),  # one missing
            st.tuples(st.sampled_from(["level", "density", "drag", "layer"]), scalar).map(
                lambda t: {**sea, t[0]: t[1]}),
            _bad_vector(3, 10.0, False).map(lambda c: {**sea, "current": c}),
            st.tuples(st.sampled_from(["amplitude", "wavelength", "phase"]), scalar).map(
                lambda t: {**sea, "waves": [{**wave, t[0]: t[1]}]}),
            st.one_of(_bad_vector(2, math.inf, False), st.just([0.0, 0.0])).map(
                lambda d: {**sea, "waves": [{**wave, "direction": d}]}),
            st.just({**sea, "waves": [wave] * 5}),
        )  # fmt: skip
    raise AssertionError(f"no bad values for {kind}.{field} ({spec})")


def required(kind: str) -> list[str]:
    return [f for f, spec in FIELDS[kind].items() if not spec.split(":")[0].endswith("?") and kind != "scene"]


def garbage():
    return st.binary(max_size=300)


def truncated(kind: str):
    good = GOOD[kind]
    return st.integers(0, len(good) - 1).map(lambda n: good[:n])


def not_a_map():
    return st.one_of(st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=20), st.binary(max_size=20),
                     st.lists(_int, max_size=5), st.none(), st.booleans()).map(_packb)  # fmt: skip


def versions(kind: str) -> tuple[int, ...]:
    """The versions the decoder of ``kind`` reads."""
    return codec.FRAME_VERSIONS if kind.startswith("frame") else (codec.VERSION,)


def bad_version(kind: str):
    known = versions(kind)
    versions_ = st.one_of(_int.filter(lambda v: v not in known), st.sampled_from([1.0, 2.0, True, "1", None, b"\x01"]))
    good = _map(GOOD[kind])
    missing = st.just({k: v for k, v in good.items() if k != "v"})
    return st.one_of(versions_.map(lambda v: {**good, "v": v}), missing).map(_packb)


def bad_field(kind: str):
    good = _map(GOOD[kind])
    return st.sampled_from(sorted(FIELDS[kind])).flatmap(
        lambda field: bad_value(kind, field).map(lambda value: _packb({**good, field: value}))
    )


def missing_field(kind: str):
    good = _map(GOOD[kind])
    names = required(kind)
    if not names:
        return st.nothing()
    return st.sampled_from(names).map(lambda field: _packb({k: v for k, v in good.items() if k != field}))


def must_reject(kind: str):
    """Payloads the decoder of ``kind`` must refuse (``garbage`` is left out: a few random bytes can be a map)."""
    return st.one_of(truncated(kind), not_a_map(), bad_version(kind), bad_field(kind), missing_field(kind))


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=10),
                  st.binary(max_size=30))  # fmt: skip


def anything(kind: str):
    """Any payload at all: garbage, the malformed ones, and nested msgpack under the kind's own field names."""
    names = st.sampled_from(sorted({"v", *FIELDS[kind], *_map(GOOD[kind])}))
    tree = st.recursive(_leaf, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.one_of(names, st.text(max_size=4)), inner,
                                                                       max_size=4)), max_leaves=12)  # fmt: skip
    versioned = st.dictionaries(names, tree, max_size=8).map(lambda d: {**d, "v": 1})
    return st.one_of(garbage(), must_reject(kind), versioned.map(_packb), tree.map(_packb))
