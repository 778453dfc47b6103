"""The wire format: every payload Kites sends, as msgpack maps with a version field ``v``.

``v`` is 1 for every payload but frames, which are at 2 (``FRAME_VERSION``: ``wind_time``
was added); a frame of v 1 is still read, with ``wind_time`` None. A decoder refuses any
other version.

Encoders take plain values and return bytes; decoders take bytes and return a frozen
dataclass, or raise ``Rejected(reason)`` with a short reason code (``not-msgpack``,
``version``, ``field:<name>``, ``non-finite:<name>``, ``range:<name>``, ``shape``, ...).
A decoder validates type, shape, range and finiteness of every field it returns, so what
it returns can go straight to the physics. ``Rejections`` counts the drops per key and
reason and logs each (key, reason) once.

Frames (``kites/sim/<worker>/<kite>/frame``) carry positions in one of two encodings:

- ``f32``: ``pos`` is rows*cols*3 little-endian float32, point ``(r, c)`` at index
  ``r*cols + c``, x y z per point.
- ``dpcm8`` (the default, ~0.85 kB for a 5 x 50 kite instead of 3 kB): every coordinate is
  quantized to the integer grid ``Q = round((p - origin) / q)`` (q = 1 mm, so the error is at
  most q/2 = 0.5 mm per coordinate, 0.87 mm in 3D, plus the float32 rounding of the decoded
  point: half a float32 ulp, 0.5 um within 10 m) and sent as a residual ``D`` against a
  prediction from its already-sent neighbours, as an int8 per coordinate in ``res``
  (rows*cols*3 bytes, same order as f32). A residual outside -127..127 is sent as the byte
  -128 and its value as the next little-endian int32 of ``ext``. With ``Q[r, c]`` per axis:

      D[0, 0] = Q[0, 0]                 D[0, 1] = Q[0, 1] - Q[0, 0]
      D[0, c] = Q[0, c] - 2 Q[0, c-1] + Q[0, c-2]             (c >= 2, along the head row)
      D[1, 0] = Q[1, 0] - Q[0, 0]
      D[r, 0] = Q[r, 0] - 2 Q[r-1, 0] + Q[r-2, 0]             (r >= 2, down the head column)
      D[r, c] = Q[r, c] - Q[r, c-1] - Q[r-1, c] + Q[r-1, c-1] (r, c >= 1)

  so a decoder rebuilds row 0 and column 0 by two running sums each, and the rest by a 2D
  running sum: ``Q[r, c] = Q[r, 0] + Q[0, c] - Q[0, 0] + sum(D[1..r, 1..c])``; then
  ``p = origin + q * Q``. Each frame stands alone: a lost frame costs nothing later.

A frame may also travel as segments (``encode_frame_segments``): each a frame of its own
run of columns with ``seg``, ``nseg``, ``col0`` and ``kite_cols`` added (``decode_frame``
returns them; a whole frame has seg 0, nseg 1, col0 0, kite_cols 0).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import zlib
from collections import Counter
from dataclasses import dataclass

import msgpack
import numpy as np
import zstandard
from numba import njit

from kite import keys
from kite.keys import NAME_PATTERN
from kite.planes import FRICTION_MAX, MAX_PLANES, Plane
from kite.spec import WIND_MAX
from kite.water import MAX_WAVES, Water, water, wave

VERSION = 1  # of every payload but frames
FRAME_VERSION = 2  # frames: 2 added wind_time; a frame of v 1 (before it) is still read, without it
FRAME_VERSIONS = (1, FRAME_VERSION)
MAX_PAYLOAD = 4 << 20  # bytes: nothing we send comes near this
MAX_POINTS = 100_000
POSITION_LIMIT = 1e4  # m: anything farther from the origin is a broken frame
DEFAULT_QUANTUM = 0.001  # m
ENCODINGS = ("dpcm8", "f32")
ESCAPE = -128
MAX_SEGMENTS = 64  # segments a frame may be split into
MAX_COUNTED_KEYS = 64  # distinct keys Rejections counts apart; then as many shapes; the rest under OTHER_KEYS
OTHER_KEYS = "(other keys)"

log = logging.getLogger("kites.codec")


class Rejected(ValueError):
    """A payload that must be dropped; ``reason`` is a short code for counting."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class Rejections:
    """Counts dropped messages per (key, reason) and logs the first of each.

    A sender chooses the keys (an anchor for an invented kite has a key of its own), so after
    ``MAX_COUNTED_KEYS`` distinct keys a new one is counted under its shape (``keys.shape``:
    ``kites/sim/*/*/anchor``), and past as many shapes under ``OTHER_KEYS``: a flood of invented
    keys cannot grow the counters, the log or a status without bound, nor hide later keys.
    """

    def __init__(self, logger: logging.Logger = log):
        self.counts: Counter[tuple[str, str]] = Counter()
        self._keys: set[str] = set()
        self._log = logger

    def _counted_as(self, key: str) -> str:
        if key in self._keys:
            return key
        if len(self._keys) < MAX_COUNTED_KEYS:
            self._keys.add(key)
            return key
        shape = keys.shape(key)
        if shape in self._keys or len(self._keys) < 2 * MAX_COUNTED_KEYS:
            self._keys.add(shape)
            return shape
        return OTHER_KEYS

    def add(self, key: str, error: Rejected) -> None:
        key = self._counted_as(key)
        first = (key, error.reason) not in self.counts
        self.counts[(key, error.reason)] += 1
        if first:
            self._log.warning("dropped a message on %s: %s", key, error)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for (key, reason), n in self.counts.items():
            out.setdefault(key, {})[reason] = n
        return out


# -- primitives ----------------------------------------------------------------------------


def _pack(fields: dict, version: int = VERSION) -> bytes:
    return msgpack.packb({"v": version, **fields}, use_bin_type=True)


def _unpack(payload, versions: tuple[int, ...] = (VERSION,)) -> dict:
    raw = bytes(payload)
    if len(raw) > MAX_PAYLOAD:
        raise Rejected("too-large", f"{len(raw)} bytes")
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types for garbage
        raise Rejected("not-msgpack", type(e).__name__) from None
    if not isinstance(data, dict):
        raise Rejected("not-a-map", type(data).__name__)
    version = data.get("v")
    if type(version) is not int or version not in versions:  # not True or 1.0, which equal 1
        raise Rejected("version", f"expected v={' or '.join(map(str, versions))}, got {repr(version)[:20]}")
    return data


def _field(data: dict, name: str, kinds, optional: bool = False):
    if name not in data:
        if optional:
            return None
        raise Rejected(f"field:{name}", "missing")
    value = data[name]
    if value is None and optional:
        return None
    if isinstance(value, bool) and bool not in (kinds if isinstance(kinds, tuple) else (kinds,)):
        raise Rejected(f"field:{name}", "a boolean")
    if not isinstance(value, kinds):
        raise Rejected(f"field:{name}", f"type {type(value).__name__}")
    return value


def _number(data: dict, name: str, lo: float, hi: float, optional: bool = False) -> float | None:
    value = _field(data, name, (int, float), optional)
    if value is None:
        return None
    value = float(value)
    if not math.isfinite(value):
        raise Rejected(f"non-finite:{name}", repr(value))
    if not lo <= value <= hi:
        raise Rejected(f"range:{name}", f"{value!r} not in [{lo}, {hi}]")
    return value


def _vector(data: dict, name: str, n: int, limit: float, optional: bool = False) -> tuple[float, ...] | None:
    value = _field(data, name, (list, tuple), optional)
    if value is None:
        return None
    if len(value) != n:
        raise Rejected("shape", f"{name} has {len(value)} entries, expected {n}")
    out = []
    for c in value:
        if isinstance(c, bool) or not isinstance(c, (int, float)):
            raise Rejected(f"field:{name}", f"entry of type {type(c).__name__}")
        if not math.isfinite(c):
            raise Rejected(f"non-finite:{name}", repr(c))
        if abs(c) > limit:
            raise Rejected(f"range:{name}", f"{c!r} beyond +-{limit:g}")
        out.append(float(c))
    return tuple(out)


def _unit_quaternion(data: dict, name: str) -> tuple[float, float, float, float]:
    """A field of 4 numbers whose norm is within 1e-3 of 1 (an orientation, wxyz)."""
    q = _vector(data, name, 4, 1.01)
    if abs(math.sqrt(sum(c * c for c in q)) - 1) > 1e-3:
        raise Rejected(f"range:{name}", "not a unit quaternion")
    return q


def _name(data: dict, name: str, optional: bool = False) -> str | None:
    value = _field(data, name, str, optional)
    if value is not None and not NAME_PATTERN.fullmatch(value):
        raise Rejected(f"field:{name}", f"{value[:40]!r} is not [A-Za-z0-9_-]{{1,64}}")
    return value


def _text(data: dict, name: str, limit: int = 200, optional: bool = True) -> str:
    value = _field(data, name, str, optional) or ""
    if len(value) > limit:
        raise Rejected(f"range:{name}", f"longer than {limit} characters")
    return value


def _name_or_empty(data: dict, name: str, optional: bool = True) -> str:
    value = _text(data, name, 64, optional)
    if value and not NAME_PATTERN.fullmatch(value):
        raise Rejected(f"field:{name}", f"{value[:40]!r} is not [A-Za-z0-9_-]{{1,64}}")
    return value


def _count(data: dict, name: str) -> int:
    value = _field(data, name, int)
    if not 0 <= value < 2**63:
        raise Rejected(f"range:{name}", repr(value))
    return value


def _names(data: dict, name: str, limit: int) -> tuple[str, ...]:
    value = _field(data, name, list)
    if len(value) > limit:
        raise Rejected("shape", f"{name} has {len(value)} entries, at most {limit}")
    for entry in value:
        if not isinstance(entry, str) or not NAME_PATTERN.fullmatch(entry):
            raise Rejected(f"field:{name}", f"{str(entry)[:40]!r} is not [A-Za-z0-9_-]{{1,64}}")
    return tuple(value)


# -- wind ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Wind:
    velocity: tuple[float, float, float]  # m/s
    origin: str  # who set it (a display client, a tool)
    time: float  # unix seconds at the sender


def encode_wind(velocity, origin: str = "", time: float = 0.0) -> bytes:
    return _pack({"velocity": [float(c) for c in velocity], "origin": origin, "time": float(time)})


WIND_FIELDS = ("v", "velocity", "origin", "time")


def decode_wind(payload) -> Wind:
    """The wind; a field it does not know is refused (``unknown-field``), so what is stored is what is flown.

    A wind is stored and handed to every worker that starts later: a field some newer sender
    means and this reader would drop cannot pass silently, so it changes ``v`` instead.
    """
    d = _unpack(payload)
    wind = Wind(_vector(d, "velocity", 3, WIND_MAX), _text(d, "origin"), _number(d, "time", 0, 1e11, True) or 0.0)
    unknown = sorted(str(name)[:40] for name in d if name not in WIND_FIELDS)
    if unknown:
        raise Rejected("unknown-field", f"{', '.join(unknown[:5])}: a wind has only {', '.join(WIND_FIELDS[1:])}")
    return wind


def wind_deleted() -> Rejected:
    """What every receiver of ``kites/wind`` counts a delete as: the wind is replaced, never deleted.

    Workers fly on in the last wind whatever happens to the key, so a delete that emptied the
    storage would only make a worker that starts later fly in its scene's wind while the others
    fly in the last one. To calm every kite, put a wind of (0, 0, 0).
    """
    return Rejected("delete", "the wind is only ever replaced: put a calm wind (0, 0, 0) instead")


# -- frames ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameHeader:
    """What a frame says besides its positions: enough to count, time and place it (``decode_frame_header``)."""

    worker: str
    kite: str
    seq: int  # per kite, +1 a frame sent
    t_sim: float  # s of simulated time
    t_send: float  # unix seconds at the sender
    # The ``time`` of the wind (kites/wind) the frame was computed in; 0 if that wind carried
    # none; None in the scene's own wind (no wind received), and in a frame of v 1.
    wind_time: float | None
    rows: int
    cols: int
    encoding: str
    nbytes: int  # size on the wire
    # A segment (``encode_frame_segments``) carries columns [col0, col0 + cols) of a kite ``kite_cols`` long.
    seg: int = 0
    nseg: int = 1
    col0: int = 0
    kite_cols: int = 0  # 0 in a whole frame: the kite is ``cols`` long

    @property
    def segmented(self) -> bool:
        """Whether this is one segment of a frame sent in segments (even a single one)."""
        return self.kite_cols > 0


@dataclass(frozen=True)
class Frame(FrameHeader):
    positions: np.ndarray = dataclasses.field(kw_only=True)  # (rows * cols, 3) float32, m


@njit(cache=True, nogil=True)
def _spatial_residuals(e, d):
    """dpcm8's residuals (see the module docstring) of e (R, W, 3) int64 into d (R, W, 3) int64."""
    rows, width = e.shape[0], e.shape[1]
    for a in range(3):
        d[0, 0, a] = e[0, 0, a]
        d[0, 1, a] = e[0, 1, a] - e[0, 0, a]
        d[1, 0, a] = e[1, 0, a] - e[0, 0, a]
    for c in range(2, width):
        for a in range(3):
            d[0, c, a] = e[0, c, a] - 2 * e[0, c - 1, a] + e[0, c - 2, a]
    for r in range(2, rows):
        for a in range(3):
            d[r, 0, a] = e[r, 0, a] - 2 * e[r - 1, 0, a] + e[r - 2, 0, a]
    for r in range(1, rows):
        for c in range(1, width):
            for a in range(3):
                d[r, c, a] = e[r, c, a] - e[r, c - 1, a] - e[r - 1, c, a] + e[r - 1, c - 1, a]


@njit(cache=True, nogil=True)
def _pack_residuals(d, res, ext, k, n_ext):
    """d (R, W, 3) int64 residuals into res (int8) from index k, each outside -127..127 as the escape
    byte and its value into ext from index n_ext; returns the new (k, n_ext)."""
    rows, width = d.shape[0], d.shape[1]
    for r in range(rows):
        for c in range(width):
            for a in range(3):
                v = d[r, c, a]
                if -127 <= v <= 127:
                    res[k] = v
                else:
                    res[k] = ESCAPE
                    ext[n_ext] = v
                    n_ext += 1
                k += 1
    return k, n_ext


@njit(cache=True, nogil=True)
def _read_residuals(res, ext, k, n_ext, d):
    """The inverse of ``_pack_residuals`` into d (R, W, 3) int64; the new (k, n_ext), n_ext -1 if ext ran out."""
    rows, width = d.shape[0], d.shape[1]
    for r in range(rows):
        for c in range(width):
            for a in range(3):
                v = np.int64(res[k])
                if v == ESCAPE:
                    if n_ext >= ext.shape[0]:
                        return k, -1
                    v = np.int64(ext[n_ext])
                    n_ext += 1
                d[r, c, a] = v
                k += 1
    return k, n_ext


@njit(cache=True, nogil=True)
def _running_sums(e):
    """The inverse of ``_spatial_residuals``, in place on e (R, W, 3) int64: residuals to grid points.

    Row 0 and column 0 take two running sums each (from their second point on) plus point (0, 0);
    the rest is Q[r, c] = Q[r, 0] + Q[0, c] - Q[0, 0] + the sum of D[1..r, 1..c], the sum taken
    down the columns, then along the rows, each pass over independent lanes (it vectorizes)."""
    rows, width = e.shape[0], e.shape[1]
    for _ in range(2):
        for c in range(2, width):
            for a in range(3):
                e[0, c, a] += e[0, c - 1, a]
        for r in range(2, rows):
            for a in range(3):
                e[r, 0, a] += e[r - 1, 0, a]
    for c in range(1, width):
        for a in range(3):
            e[0, c, a] += e[0, 0, a]
    for r in range(1, rows):
        for a in range(3):
            e[r, 0, a] += e[0, 0, a]
    for r in range(2, rows):
        for c in range(1, width):
            for a in range(3):
                e[r, c, a] += e[r - 1, c, a]
    for c in range(2, width):
        for r in range(1, rows):
            for a in range(3):
                e[r, c, a] += e[r, c - 1, a]
    for r in range(1, rows):
        for c in range(1, width):
            for a in range(3):
                e[r, c, a] += e[r, 0, a] + e[0, c, a] - e[0, 0, a]


@njit(cache=True, nogil=True)
def _encode_dpcm8(p, origin, quantum, res, ext):
    """Residuals of the quantized positions p (R, C, 3) into res (R*C*3 int8) and ext (int32);
    returns the number of escapes, or -1 if a position is not finite or too far from origin.

    Q is formed on the integer grid and D follows the module docstring's formulas exactly.
    """
    rows, cols = p.shape[0], p.shape[1]
    q = np.empty((rows, cols, 3), np.int64)
    limit = 2.0**28  # |Q| below this keeps every residual (at most 4 |Q|) inside int32
    for r in range(rows):
        for c in range(cols):
            for a in range(3):
                step = (p[r, c, a] - origin[a]) / quantum
                if not (abs(step) < limit):  # also catches NaN
                    return -1
                q[r, c, a] = np.int64(np.rint(step))
    d = np.empty((rows, cols, 3), np.int64)
    _spatial_residuals(q, d)
    return _pack_residuals(d, res, ext, 0, 0)[1]


@njit(cache=True, nogil=True)
def _decode_dpcm8(res, ext, rows, cols, origin, quantum, out):
    """Positions from residuals, into out (R*C, 3) float32: the inverse of ``_encode_dpcm8``.

    Returns 0, or -1 if the escapes and ext disagree, or -2 if a point lies beyond POSITION_LIMIT.
    """
    q = np.empty((rows, cols, 3), np.int64)
    _, n_ext = _read_residuals(res, ext, 0, 0, q)
    if n_ext != ext.shape[0]:  # ran out (-1), or some left over
        return -1
    _running_sums(q)
    for r in range(rows):
        for c in range(cols):
            for a in range(3):
                x = origin[a] + quantum * q[r, c, a]
                if not (abs(x) <= POSITION_LIMIT):
                    return -2
                out[r * cols + c, a] = x
    return 0


def encode_frame(
    worker: str,
    kite: str,
    seq: int,
    t_sim: float,
    t_send: float,
    rows: int,
    cols: int,
    positions: np.ndarray,
    encoding: str = "dpcm8",
    quantum: float = DEFAULT_QUANTUM,
    wind_time: float | None = None,
) -> bytes:
    """positions: (rows * cols, 3), m; ``wind_time``: ``Frame.wind_time``."""
    p = np.asarray(positions, np.float64).reshape(rows, cols, 3)
    head = {"worker": worker, "kite": kite, "seq": int(seq), "t_sim": float(t_sim), "t_send": float(t_send),
            "wind_time": None if wind_time is None else float(wind_time), "rows": int(rows), "cols": int(cols),
            "enc": encoding}  # fmt: skip
    if encoding == "f32":
        return _pack({**head, "pos": p.astype("<f4").tobytes()}, FRAME_VERSION)
    if encoding != "dpcm8":
        raise ValueError(f"encoding: must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    origin = p[0, 0].copy()
    res = np.empty(rows * cols * 3, np.int8)
    ext = np.empty(rows * cols * 3, "<i4")
    n_ext = _encode_dpcm8(p, origin, float(quantum), res, ext)
    if n_ext < 0:
        raise ValueError(f"positions: must be finite and within 2**28 quanta ({quantum:g} m) of point 0")
    fields = {"q": float(quantum), "origin": origin.tolist(), "res": res.tobytes(), "ext": ext[:n_ext].tobytes()}
    return _pack({**head, **fields}, FRAME_VERSION)


def _frame_header(d: dict, nbytes: int) -> FrameHeader:
    worker, kite = _name(d, "worker"), _name(d, "kite")
    seq = _field(d, "seq", int)
    if seq < 0:
        raise Rejected("range:seq", repr(seq))
    t_sim, t_send = _number(d, "t_sim", 0, 1e12), _number(d, "t_send", 0, 1e11)
    wind_time = None
    if d["v"] >= 2:
        if "wind_time" not in d:
            raise Rejected("field:wind_time", "missing (nil says the scene's own wind)")
        wind_time = _number(d, "wind_time", 0, 1e11, optional=True)
    rows, cols = _field(d, "rows", int), _field(d, "cols", int)
    if rows < 2 or cols < 3 or rows * cols > MAX_POINTS:
        raise Rejected("shape", f"{rows} x {cols} points")
    enc = _field(d, "enc", str)
    if enc not in ENCODINGS:
        raise Rejected("field:enc", f"{enc[:20]!r} is not one of {', '.join(ENCODINGS)}")
    seg, nseg, col0, kite_cols = 0, 1, 0, 0
    if "nseg" in d:
        seg, nseg, col0, kite_cols = (_field(d, name, int) for name in ("seg", "nseg", "col0", "kite_cols"))
        if not (1 <= nseg <= MAX_SEGMENTS and 0 <= seg < nseg and 0 <= col0 and col0 + cols <= kite_cols):
            raise Rejected("range:seg", f"segment {seg} of {nseg}, columns {col0}+{cols} of {kite_cols}")
        if rows * kite_cols > MAX_POINTS:
            raise Rejected("shape", f"{rows} x {kite_cols} points")
    return FrameHeader(worker, kite, seq, t_sim, t_send, wind_time, rows, cols, enc, nbytes, seg, nseg, col0,
                       kite_cols)  # fmt: skip


def decode_frame_header(payload) -> FrameHeader:
    """A frame's header, every field checked as ``decode_frame`` checks it, without decoding the positions.

    About 2 us: cheap enough for a callback that sees every frame (to count arrivals, losses and
    latency) while positions are decoded only for the frames that are drawn.
    """
    raw = bytes(payload)
    return _frame_header(_unpack(raw, FRAME_VERSIONS), len(raw))


def decode_frame(payload) -> Frame:
    raw = bytes(payload)
    d = _unpack(raw, FRAME_VERSIONS)
    head = _frame_header(d, len(raw))
    rows, cols = head.rows, head.cols
    n = rows * cols * 3
    if head.encoding == "f32":
        pos = _field(d, "pos", bytes)
        if len(pos) != 4 * n:
            raise Rejected("shape", f"pos has {len(pos)} bytes, expected {4 * n}")
        positions = np.frombuffer(pos, "<f4").astype(np.float32).reshape(-1, 3)
        if not np.all(np.isfinite(positions)):
            raise Rejected("non-finite:pos")
        if np.abs(positions).max() > POSITION_LIMIT:
            raise Rejected("range:pos", f"a point beyond {POSITION_LIMIT:g} m")
    else:
        quantum = _number(d, "q", 1e-6, 1.0)
        origin = np.array(_vector(d, "origin", 3, POSITION_LIMIT))
        res, ext = _field(d, "res", bytes), _field(d, "ext", bytes)
        if len(res) != n:
            raise Rejected("shape", f"res has {len(res)} bytes, expected {n}")
        if len(ext) % 4:
            raise Rejected("shape", f"ext has {len(ext)} bytes, not a whole number of int32")
        positions = np.empty((rows * cols, 3), np.float32)
        status = _decode_dpcm8(np.frombuffer(res, np.int8), np.frombuffer(ext, "<i4"), rows, cols, origin,
                               quantum, positions)  # fmt: skip
        if status == -1:
            raise Rejected(
                "shape",
                f"ext has {len(ext)} bytes for {np.count_nonzero(np.frombuffer(res, np.int8) == ESCAPE)} escapes",
            )
        if status == -2:
            raise Rejected("range:pos", f"a point beyond {POSITION_LIMIT:g} m")
    return Frame(**vars(head), positions=positions)


def segment_columns(cols: int, segments: int) -> list[tuple[int, int]]:
    """[c0, c1) of each of ``segments`` near-equal runs of columns; ValueError if one would be under 3 wide."""
    if not 1 <= segments <= MAX_SEGMENTS or cols // segments < 3:
        raise ValueError(f"segments: must be 1 to {min(MAX_SEGMENTS, cols // 3)} for {cols} columns, got {segments}")
    edges = [round(i * cols / segments) for i in range(segments + 1)]
    return list(zip(edges[:-1], edges[1:], strict=True))


def encode_frame_segments(
    worker: str,
    kite: str,
    seq: int,
    t_sim: float,
    t_send: float,
    rows: int,
    cols: int,
    positions: np.ndarray,
    segments: int,
    encoding: str = "dpcm8",
    quantum: float = DEFAULT_QUANTUM,
    wind_time: float | None = None,
) -> list[bytes]:
    """One frame as ``segments`` payloads, each a frame of its own columns (at least 3) that decodes alone.

    Like the 2002 piece's UDP segments: a lost segment leaves that stretch of the tail as it
    was (a kink) while the rest moves on. Each payload is an ordinary frame of ``rows`` x
    (c1 - c0) points (so dpcm8's prediction starts afresh in each) plus ``seg``, ``nseg``,
    ``col0`` and ``kite_cols``; all carry the frame's ``seq``.
    """
    p = np.asarray(positions).reshape(rows, cols, 3)
    out = []
    for i, (c0, c1) in enumerate(segment_columns(cols, segments)):
        part = encode_frame(worker, kite, seq, t_sim, t_send, rows, c1 - c0, p[:, c0:c1].reshape(-1, 3), encoding,
                            quantum, wind_time)  # fmt: skip
        fields = msgpack.unpackb(part, raw=False)
        fields.update(seg=i, nseg=segments, col0=c0, kite_cols=cols)
        out.append(msgpack.packb(fields, use_bin_type=True))
    return out


# -- the display stream: a worker's frames in batches, coded against the frame before -------------

STREAM_VERSION = 1
STREAM_ENCODING = "tdpcm8"
KEY_EVERY = 10  # frames of a kite between two of its key frames (a loss costs at most this many)
MAX_KEY_EVERY = 600
BATCH_KITES = 64  # kites a batch holds at most: a frame of more kites goes out as several batches
MAX_BATCH_KITES = 4096
MAX_RESIDUALS = 8 << 20  # bytes a batch's residuals may decompress to (64 kites of 5 x 50: 48 kB)
GRID_LIMIT = 2**28  # quanta: |Q| below this keeps every residual (at most 4 |Q|) inside int32
ZSTD_LEVEL = 1  # measured on 64 gusty 5 x 50 kites: level 3 is no smaller and 1.6x slower


@dataclass(frozen=True)
class BatchHeader:
    """What a batch says besides its residuals (``decode_batch_header``): enough to count and time its frames."""

    worker: str
    t_sim: float  # s of simulated time, of every frame in the batch
    t_send: float  # unix seconds at the sender
    wind_time: float | None  # as ``FrameHeader.wind_time``
    rows: int
    cols: int  # columns in this batch: [col0, col0 + cols) of kites ``kite_cols`` long
    kite_cols: int
    col0: int
    seg: int
    nseg: int
    quantum: float  # m
    key_every: int  # the sender's spacing of key frames, in frames of a kite
    kites: tuple[str, ...]
    seqs: tuple[int, ...]  # each kite's frame seq (as ``FrameHeader.seq``)
    key: np.ndarray  # (K,) bool: the kite's frame is a key frame (coded alone)
    nbytes: int  # size on the wire


@njit(cache=True, nogil=True)
def _encode_batch(x, due, slots, key, c0, c1, inv_q, state, res, ext):
    """Code columns [c0, c1) of the kites ``due`` of x (K, R*C, 3) positions, m, into res (int8) and ext (int32).

    slots (M,): each due kite's row in state (S, R, C, 3) int32, the grid point Q it was last
    sent at, which becomes this frame's Q. A key frame codes Q itself, any other Q minus the
    state, both by dpcm8's spatial prediction restarted at column c0 (so W = c1 - c0 >= 2).
    Returns the number of escapes, or -1 - m if due kite m has a point that is not finite or
    not within GRID_LIMIT quanta of the world origin (and then nothing was written to state).
    """
    m_count = due.shape[0]
    rows, cols = state.shape[1], state.shape[2]
    width = c1 - c0
    for m in range(m_count):  # check every kite first: a bad one leaves the state as it was
        for r in range(rows):
            for c in range(c0, c1):
                for a in range(3):
                    if not (abs(np.float64(x[due[m], r * cols + c, a]) * inv_q) < GRID_LIMIT):  # also NaN
                        return -1 - m
    e = np.empty((rows, width, 3), np.int64)
    d = np.empty((rows, width, 3), np.int64)
    n_ext = 0
    k = 0
    for m in range(m_count):
        s, i = slots[m], due[m]
        for r in range(rows):
            for c in range(width):
                for a in range(3):
                    q = np.int64(np.rint(np.float64(x[i, r * cols + c0 + c, a]) * inv_q))
                    e[r, c, a] = q if key[m] else q - state[s, r, c0 + c, a]
                    state[s, r, c0 + c, a] = q
        _spatial_residuals(e, d)
        k, n_ext = _pack_residuals(d, res, ext, k, n_ext)
    return n_ext


@njit(cache=True, nogil=True)
def _decode_batch(res, ext, slots, key, take, c0, width, quantum, state, scratch, out):
    """The inverse of ``_encode_batch`` for the kites with take[m]: their Q into state (S, R, C, 3) int32,
    and each such kite's whole positions, q * Q in float64 rounded to float32, into out[m] (R*C, 3).

    scratch: int64, at least as long as res (reused: a fresh array this size would be fresh pages).
    A kite with take[m] false (a frame coded against one this receiver does not have) is
    passed over. Returns 0; -1 if the escapes and ext disagree; -2 - m if kite m would land
    beyond POSITION_LIMIT or the grid. On an error nothing was written to state.
    """
    m_count = slots.shape[0]
    rows = state.shape[1]
    per_kite = rows * width * 3
    if res.shape[0] != m_count * per_kite or scratch.shape[0] < res.shape[0]:
        return -1
    q = scratch[: res.shape[0]].reshape((m_count, rows, width, 3))
    limit = np.int64(min(float(GRID_LIMIT), math.floor(POSITION_LIMIT / quantum)))
    n_ext = 0
    k = 0
    for m in range(m_count):
        e = q[m]
        k, n_ext = _read_residuals(res, ext, k, n_ext, e)
        if n_ext < 0:
            return -1
        if not take[m]:
            continue
        _running_sums(e)
        s = slots[m]
        if not key[m]:
            for r in range(rows):
                for c in range(width):
                    for a in range(3):
                        e[r, c, a] += state[s, r, c0 + c, a]
        worst = np.int64(0)
        for r in range(rows):
            for c in range(width):
                for a in range(3):
                    worst = max(worst, abs(e[r, c, a]))
        if worst > limit:
            return -2 - m
    if n_ext != ext.shape[0]:
        return -1
    cols = state.shape[2]
    for m in range(m_count):
        if take[m]:
            s = slots[m]
            for r in range(rows):
                for c in range(width):
                    for a in range(3):
                        state[s, r, c0 + c, a] = q[m, r, c, a]
            for r in range(rows):
                for c in range(cols):
                    for a in range(3):
                        out[m, r * cols + c, a] = np.float32(quantum * state[s, r, c, a])
    return 0


class _Slots:
    """Rows of a (S, R, C, 3) int32 grid-point array, one per kite name, grown as kites come."""

    def __init__(self, rows: int, cols: int):
        self.of: dict[str, int] = {}
        self.free: list[int] = []
        self.state = np.zeros((4, rows, cols, 3), np.int32)

    def get(self, name: str) -> int:
        slot = self.of.get(name)
        if slot is None:
            if not self.free:
                old = self.state
                self.state = np.zeros((2 * len(old), *old.shape[1:]), np.int32)
                self.state[: len(old)] = old
                self.free = list(range(2 * len(old) - 1, len(old) - 1, -1))
            slot = self.of[name] = self.free.pop()
        return slot

    def forget(self, name: str) -> None:
        slot = self.of.pop(name, None)
        if slot is not None:
            self.free.append(slot)


def key_phase(name: str, key_every: int) -> int:
    """The seq (modulo ``key_every``) of a kite's key frames: spread by name so that batches stay level."""
    return zlib.crc32(name.encode()) % key_every


class StreamEncoder:
    """A worker's frames of kites of one shape (``rows`` x ``cols``) as batches for ``kites/sim/<worker>/stream``.

    Each kite's frame is coded against the frame of it sent before (a key frame, every
    ``key_every`` of the kite's frames and whenever the encoder has none, against nothing),
    so a receiver that lost a frame of a kite waits for its next key frame. With
    ``segments`` > 1 each batch holds one run of columns of its kites, coded alone (a lost
    batch leaves that stretch of its kites as it was: a kink). The residuals of a batch go
    zstd-compressed as one block.
    """

    def __init__(self, worker: str, rows: int, cols: int, segments: int = 1, quantum: float = DEFAULT_QUANTUM,
                 key_every: int = KEY_EVERY, batch_kites: int = BATCH_KITES):  # fmt: skip
        if not 1 <= key_every <= MAX_KEY_EVERY:
            raise ValueError(f"key_every: must be 1 to {MAX_KEY_EVERY}, got {key_every}")
        if not 1 <= batch_kites <= MAX_BATCH_KITES:
            raise ValueError(f"batch_kites: must be 1 to {MAX_BATCH_KITES}, got {batch_kites}")
        self.worker, self.rows, self.cols = keys.check_name(worker, "worker"), rows, cols
        self.columns = segment_columns(cols, segments)
        self.quantum, self.key_every, self.batch_kites = float(quantum), key_every, batch_kites
        self.slots = _Slots(rows, cols)
        self._phase: dict[str, int] = {}
        self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)

    def forget(self, name: str) -> None:
        """``name`` stopped flying (or changed shape): its next frame is a key frame."""
        self.slots.forget(name)

    def encode(self, x: np.ndarray, due: np.ndarray, names: list[str], seqs: list[int], t_sim: float,
               t_send: float, wind_time: float | None) -> list[bytes]:  # fmt: skip
        """Batches of the kites ``due`` (indices into x (K, rows*cols, 3), m; ``names`` and ``seqs`` theirs).

        ValueError (naming the kite) if a kite's positions are not finite or beyond the grid;
        then no kite's state has changed.
        """
        out = []
        for start in range(0, len(due), self.batch_kites):
            part = slice(start, start + self.batch_kites)
            out += self._encode(x, np.asarray(due[part], np.int64), names[part], seqs[part], t_sim, t_send, wind_time)
        return out

    def _encode(self, x, due, names, seqs, t_sim, t_send, wind_time) -> list[bytes]:
        fresh = [n not in self.slots.of for n in names]
        phases = [self._phase.get(n) for n in names]
        for i, n in enumerate(names):
            if phases[i] is None:
                phases[i] = self._phase[n] = key_phase(n, self.key_every)
        key = np.array([f or (s - p) % self.key_every == 0 for f, s, p in zip(fresh, seqs, phases, strict=True)])
        slots = np.array([self.slots.get(n) for n in names], np.int64)
        state = self.slots.state
        saved = state[slots].copy() if len(self.columns) > 1 else None  # a later segment's failure undoes the earlier
        head = {"worker": self.worker, "t_sim": float(t_sim), "t_send": float(t_send),
                "wind_time": None if wind_time is None else float(wind_time), "rows": self.rows,
                "kite_cols": self.cols, "nseg": len(self.columns), "q": self.quantum, "key_every": self.key_every,
                "enc": STREAM_ENCODING, "kites": list(names), "seq": [int(s) for s in seqs],
                "key": key.astype(np.uint8).tobytes()}  # fmt: skip
        out = []
        for seg, (c0, c1) in enumerate(self.columns):
            n = len(due) * self.rows * (c1 - c0) * 3
            res, ext = np.empty(n, np.int8), np.empty(n, "<i4")
            n_ext = _encode_batch(x, due, slots, key, c0, c1, 1.0 / self.quantum, state, res, ext)
            if n_ext < 0:
                if saved is not None:
                    state[slots] = saved
                for n_ in [names[i] for i, f in enumerate(fresh) if f]:
                    self.slots.forget(n_)
                raise ValueError(f"positions of kite {names[-1 - n_ext]!r}: must be finite and within "
                                 f"{GRID_LIMIT:.3g} quanta ({self.quantum:g} m) of the origin")  # fmt: skip
            fields = {**head, "seg": seg, "col0": c0, "cols": c1 - c0, "zres": self._zstd.compress(res.tobytes()),
                      "ext": ext[:n_ext].tobytes()}  # fmt: skip
            out.append(_pack(fields, STREAM_VERSION))
        return out


def _batch_header(d: dict, nbytes: int) -> BatchHeader:
    worker = _name(d, "worker")
    t_sim, t_send = _number(d, "t_sim", 0, 1e12), _number(d, "t_send", 0, 1e11)
    if "wind_time" not in d:
        raise Rejected("field:wind_time", "missing (nil says the scene's own wind)")
    wind_time = _number(d, "wind_time", 0, 1e11, optional=True)
    enc = _field(d, "enc", str)
    if enc != STREAM_ENCODING:
        raise Rejected("field:enc", f"{enc[:20]!r} is not {STREAM_ENCODING}")
    rows, cols, kite_cols = (_field(d, name, int) for name in ("rows", "cols", "kite_cols"))
    seg, nseg, col0 = (_field(d, name, int) for name in ("seg", "nseg", "col0"))
    if rows < 2 or kite_cols < 3 or rows * kite_cols > MAX_POINTS:
        raise Rejected("shape", f"{rows} x {kite_cols} points")
    if not (1 <= nseg <= MAX_SEGMENTS and 0 <= seg < nseg and 0 <= col0 and cols >= 1 and col0 + cols <= kite_cols):
        raise Rejected("range:seg", f"segment {seg} of {nseg}, columns {col0}+{cols} of {kite_cols}")
    if cols < 2 and nseg == 1:
        raise Rejected("shape", f"{cols} columns")
    quantum = _number(d, "q", 1e-6, 1.0)
    key_every = _field(d, "key_every", int)
    if not 1 <= key_every <= MAX_KEY_EVERY:
        raise Rejected("range:key_every", repr(key_every))
    kites = _names(d, "kites", MAX_BATCH_KITES)
    seqs = _field(d, "seq", list)
    if len(seqs) != len(kites) or any(type(s) is not int or not 0 <= s < 2**63 for s in seqs):
        raise Rejected("field:seq", f"{len(seqs)} entries for {len(kites)} kites, each an int >= 0")
    if len(set(kites)) != len(kites):
        raise Rejected("field:kites", "a kite named twice")
    flags = _field(d, "key", bytes)
    if len(flags) != len(kites) or (flags and max(flags) > 1):
        raise Rejected("field:key", f"{len(flags)} bytes for {len(kites)} kites, each 0 or 1")
    key = np.frombuffer(flags, np.uint8).astype(bool)
    return BatchHeader(worker, t_sim, t_send, wind_time, rows, cols, kite_cols, col0, seg, nseg, quantum, key_every,
                       kites, tuple(seqs), key, nbytes)  # fmt: skip


def decode_batch_header(payload) -> BatchHeader:
    """A batch's header, every field checked as ``StreamDecoder.decode`` checks it, without its residuals."""
    raw = bytes(payload)
    return _batch_header(_unpack(raw, (STREAM_VERSION,)), len(raw))


@dataclass(frozen=True)
class Batch:
    """What a batch gave a receiver: the kites it could decode, with their whole positions now."""

    header: BatchHeader
    kites: tuple[str, ...]  # decoded: key frames, and frames coded against the one the receiver holds
    seqs: tuple[int, ...]
    positions: np.ndarray  # (len(kites), rows * kite_cols, 3) float32, m (a kite's other segments as they were)
    waiting: tuple[str, ...]  # not decoded: coded against a frame this receiver lost or never had


class _Held(_Slots):
    """A receiver's kites of one shape: their grid points, and per kite the seq it holds of each
    segment (-2: none), the segments it has had once (bits) and the number of segments it comes in."""

    def __init__(self, rows: int, cols: int):
        super().__init__(rows, cols)
        self.last = np.full((len(self.state), MAX_SEGMENTS), -2, np.int64)
        self.seen = np.zeros(len(self.state), np.int64)
        self.nseg = np.ones(len(self.state), np.int64)

    def get(self, name: str) -> int:
        size = len(self.state)
        slot = super().get(name)
        if len(self.state) > size:  # grown: the per-kite arrays too
            grow = len(self.state) - size
            self.last = np.concatenate([self.last, np.full((grow, MAX_SEGMENTS), -2, np.int64)])
            self.seen = np.concatenate([self.seen, np.zeros(grow, np.int64)])
            self.nseg = np.concatenate([self.nseg, np.ones(grow, np.int64)])
        return slot

    def clear(self, slots: np.ndarray) -> None:
        self.last[slots], self.seen[slots] = -2, 0


class StreamDecoder:
    """A receiver of one worker's stream: each kite's last grid points and frame, to decode the next against."""

    def __init__(self):
        self._held: dict[tuple[int, int], _Held] = {}  # (rows, kite_cols) -> kites of that shape
        self._where: dict[str, tuple[tuple[int, int], int]] = {}  # kite -> (its shape, its slot there)
        self._unzip = zstandard.ZstdDecompressor()
        self._scratch = np.empty(0, np.int64)

    def forget(self, name: str) -> None:
        where = self._where.pop(name, None)
        if where is not None:
            self._held[where[0]].forget(name)

    def _slots(self, head: BatchHeader, held: _Held, shape) -> tuple[np.ndarray, list[str]]:
        """The slots of the batch's kites (new ones for kites new to this shape) and the new kites."""
        where, slots, fresh = self._where, [], []
        for kite in head.kites:
            w = where.get(kite)
            if w is None or w[0] != shape:  # new, or of a new shape: what was held is of no use
                if w is not None:
                    self.forget(kite)
                slot = held.get(kite)
                held.clear(np.array([slot]))
                held.nseg[slot] = head.nseg
                where[kite] = (shape, slot)
                fresh.append(kite)
            else:
                slot = w[1]
            slots.append(slot)
        return np.array(slots, np.int64), fresh

    def decode(self, payload, worker: str | None = None) -> Batch:
        """Decode a batch (of ``worker``'s stream, if given: another worker's batch is refused as
        ``field:worker``); raises Rejected (and then holds what it held before) if any part of it is bad."""
        raw = bytes(payload)
        d = _unpack(raw, (STREAM_VERSION,))
        head = _batch_header(d, len(raw))
        if worker is not None and head.worker != worker:
            raise Rejected("field:worker", f"{head.worker!r} on {worker!r}'s stream")
        zres, ext = _field(d, "zres", bytes), _field(d, "ext", bytes)
        n = len(head.kites) * head.rows * head.cols * 3
        if n > MAX_RESIDUALS:
            raise Rejected("shape", f"{n} residuals in one batch, at most {MAX_RESIDUALS}")
        try:
            size = zstandard.frame_content_size(zres)
        except zstandard.ZstdError:
            size = None
        if size != n:
            raise Rejected("shape", f"zres does not say it holds {n} bytes")
        try:
            res = np.frombuffer(self._unzip.decompress(zres), np.int8)
        except zstandard.ZstdError as e:
            raise Rejected("zres", str(e)[:80]) from None
        if len(ext) % 4:
            raise Rejected("shape", f"ext has {len(ext)} bytes, not a whole number of int32")
        shape = (head.rows, head.kite_cols)
        held = self._held.get(shape)
        if held is None:
            held = self._held[shape] = _Held(*shape)
        slots, fresh = self._slots(head, held, shape)
        renumbered = held.nseg[slots] != head.nseg  # the worker's --segments changed: nothing held counts
        seqs = np.array(head.seqs, np.int64)
        take = head.key | ((held.last[slots, head.seg] == seqs - 1) & ~renumbered)
        if len(self._scratch) < n:
            self._scratch = np.empty(n, np.int64)
        out = np.empty((len(head.kites), head.rows * head.kite_cols, 3), np.float32)  # the Batch's, so new
        status = _decode_batch(res, np.frombuffer(ext, "<i4"), slots, head.key, take, head.col0, head.cols,
                               head.quantum, held.state, self._scratch, out)  # fmt: skip
        if status:
            for kite in fresh:
                self.forget(kite)
            if status == -1:
                raise Rejected("shape", f"ext has {len(ext)} bytes for {np.count_nonzero(res == ESCAPE)} escapes")
            raise Rejected("range:pos", f"kite {head.kites[-2 - status]!r}: a point beyond {POSITION_LIMIT:g} m")
        held.clear(slots[renumbered])
        held.nseg[slots[renumbered]] = head.nseg
        taken = slots[take]
        held.last[taken, head.seg] = seqs[take]
        held.seen[taken] |= 1 << head.seg
        shown = take & (held.seen[slots] == (1 << head.nseg) - 1)  # every segment has arrived once
        for kite in [head.kites[m] for m in np.flatnonzero(~take)]:
            if kite in fresh:  # never decoded: nothing is held for it
                self.forget(kite)
        index = np.flatnonzero(shown)
        positions = out if len(index) == len(out) else out[index]
        return Batch(head, tuple(head.kites[m] for m in index), tuple(head.seqs[m] for m in index), positions,
                     tuple(head.kites[m] for m in np.flatnonzero(~take)))  # fmt: skip


# -- commands to a worker ------------------------------------------------------------------------


@dataclass(frozen=True)
class Anchor:
    head: tuple[float, float, float]  # new head centre, m
    heading: float | None  # radians, or None to keep it
    origin: str
    time: float


def encode_anchor(head, heading: float | None = None, origin: str = "", time: float = 0.0) -> bytes:
    fields = {"head": [float(c) for c in head], "origin": origin, "time": float(time)}
    if heading is not None:
        fields["heading"] = float(heading)
    return _pack(fields)


def decode_anchor(payload) -> Anchor:
    d = _unpack(payload)
    return Anchor(
        _vector(d, "head", 3, 1000.0),
        _number(d, "heading", -1e3, 1e3, optional=True),
        _text(d, "origin"),
        _number(d, "time", 0, 1e11, True) or 0.0,
    )


@dataclass(frozen=True)
class Imagery:
    imagery: str


def encode_imagery(imagery: str) -> bytes:
    return _pack({"imagery": imagery})


def decode_imagery(payload) -> Imagery:
    return Imagery(_name(_unpack(payload), "imagery"))


# -- what a worker reports ----------------------------------------------------------------------

MAX_LISTED = 10_000  # names a status lists (kites, cameras): as many kites as a scene may fly
MAX_REJECTED_KEYS = 2 * MAX_COUNTED_KEYS + 1  # what Rejections.as_dict can hold


@dataclass(frozen=True)
class FrameRates:
    """frames/s a worker sends a kite at: seen and moving, unseen by every live camera, at rest."""

    full: float
    unseen: float
    rest: float


@dataclass(frozen=True)
class WindLatency:
    """ms from a wind's ``time`` to its application by the worker, over its last timestamped winds."""

    p50: float | None  # None until a timestamped wind has been applied
    p99: float | None
    max: float | None
    n: int  # winds summarized


@dataclass(frozen=True)
class GuardCount:
    """One kite's guard counters (``kite.flock.GuardCounts``), totals since the worker started."""

    events: int  # step calls in which the kite failed the check at full dt
    unrecovered: int  # step calls after which it was frozen at its last good state


@dataclass(frozen=True, kw_only=True)
class Status:
    """A worker's report on ``kites/sim/<worker>/status``, every 0.5 s; rates are over that window.

    Every field is on the wire, under its own name; docs/wire.md gives each its unit.
    """

    worker: str
    site: str  # where the worker runs, free text, "" if not said
    t: float  # s of sim time
    t_send: float  # unix s at the sender
    kites: tuple[str, ...]  # the kites it flies
    dt: float  # s, the finest step of its flocks (0 without kites)
    integrator: str
    fps: float  # frames/s of a kite sent at the full rate
    encoding: str  # of its frames: one of ENCODINGS
    segments: int  # frames go out in this many segments (1: whole)
    steps_per_s: float  # flock steps a second (each steps all of a flock's kites)
    kite_steps_per_s: float
    realtime_factor: float  # s of sim time flown per s of wall time
    step_cost_ms: float  # per frame, all flocks
    publish_cost_ms: float  # per frame, encoding and putting every kite's frame
    frame_budget_ms: float  # one frame period
    load: float  # fraction of wall time the loop was busy
    lag_s: float  # how late the last frame started, at most 0.1
    lag_max_s: float  # the latest over the window
    behind: bool  # time was given up in this window: the kites fly in slow motion
    dropped_s: float  # s of wall time given up, in total
    guard_events: int  # totals since the worker started
    unrecovered: int
    guard: dict[str, GuardCount]  # the kites the guard ever caught
    frames_sent: int
    anchors: int  # anchors applied
    kites_added: int
    kites_removed: int
    wind: tuple[float, float, float]  # m/s, the wind it flies in
    wind_applied: int  # live wind samples applied
    wind_latency_ms: WindLatency
    connected: bool  # to a router
    reconnects: int
    rejected: dict[str, dict[str, int]]  # key (or key shape) -> reason -> messages dropped
    rejected_total: int
    frame_rates: FrameRates
    rest_speed: float  # m/s: a kite whose points are all slower is at rest
    cameras: tuple[str, ...]  # the display clients whose camera counts
    kites_unseen: int  # at the last frame
    kites_at_rest: int
    frames_skipped: int  # kite frames left out (unseen or at rest), in total
    kites_asleep: int = 0  # not stepped at the last frame (kite.flock, "Sleeping"); optional: 0 from older workers
    # Contacts (kite/collide.py), optional: a worker from before them sends none.
    # "" (kites pass through each other), "within" (the worker's kites touch), "async" or "sync" (and other
    # workers' kites)
    collisions: str = ""
    contacts_per_s: float = 0.0  # contacts resolved a second (a pair held apart for a step counts once a step)
    collision_cost_ms: float = 0.0  # per frame: the broad and narrow phases (kite/collide.py)
    remote_kites: int = 0  # other workers' kites near its own at the last frame (sim.contacts)
    remote_penetrating: float = 0.0  # of the frames with such kites near, the share with one of its kites inside theirs
    lockstep_group: tuple[str, ...] = ()  # sync: the workers its last frame waited for
    lockstep_wait_ms: float = 0.0  # sync: how long a frame waited for its group, on average
    peers_left: int = 0  # workers it stopped hearing from (and stopped waiting for)


_STATUS_FIELDS = tuple(f.name for f in dataclasses.fields(Status))


def _positive_rate(data: dict, name: str) -> float:
    value = _number(data, name, 0.0, 1000.0)
    if value == 0:
        raise Rejected(f"range:{name}", "0 frames/s")
    return value


def _latency(data: dict, name: str) -> float | None:
    return _number(data, name, -1e12, 1e12, optional=True)  # across machines a sender's clock may run ahead


def _record(data: dict, name: str, kind, read):
    """A nested map of ``kind``'s fields, each read by ``read(map, field)``; a reason names ``name.field``."""
    inner = _field(data, name, dict)
    try:
        return kind(**{f.name: read(inner, f.name) for f in dataclasses.fields(kind)})
    except Rejected as e:
        what, _, field_name = e.reason.partition(":")
        raise Rejected(f"{what}:{name}.{field_name}" if field_name else e.reason, e.detail) from None


def _records_by_name(kind, read):
    """A reader of a map from names (kites, workers) to records of ``kind``, each field read by ``read``."""

    def records(data: dict, name: str) -> dict:
        value = _field(data, name, dict)
        if len(value) > MAX_LISTED:
            raise Rejected("shape", f"{name} has {len(value)} entries, at most {MAX_LISTED}")
        out = {}
        for key, fields in value.items():
            if not (isinstance(key, str) and NAME_PATTERN.fullmatch(key) and isinstance(fields, dict)):
                raise Rejected(f"field:{name}", f"{str(key)[:40]!r}: expected a name and a map")
            out[key] = _record({name: fields}, name, kind, read)
        return out

    return records


def _rejected(data: dict, name: str) -> dict[str, dict[str, int]]:
    value = _field(data, name, dict)
    if len(value) > MAX_REJECTED_KEYS:
        raise Rejected("shape", f"{name} has {len(value)} keys, at most {MAX_REJECTED_KEYS}")
    out = {}
    for key, reasons in value.items():
        # A key is as long as its sender made it (an anchor for an invented kite): only the payload's size bounds it.
        if not (isinstance(key, str) and isinstance(reasons, dict) and len(reasons) <= 1000):
            raise Rejected(f"field:{name}", f"{str(key)[:40]!r}: expected a key and a map of reasons")
        for why, n in reasons.items():
            if not (isinstance(why, str) and type(n) is int and n >= 0):
                raise Rejected(f"field:{name}", f"{key[:40]!r}: {str(why)[:40]!r}: {str(n)[:40]}")
        out[key] = dict(reasons)
    return out


def _one_of(values):
    def read(data: dict, name: str) -> str:
        value = _field(data, name, str)
        if value not in values:
            raise Rejected(f"field:{name}", f"{value[:20]!r} is not one of {', '.join(values)}")
        return value

    return read


def _segments(data: dict, name: str) -> int:
    value = _field(data, name, int)
    if not 1 <= value <= MAX_SEGMENTS:
        raise Rejected(f"range:{name}", f"{value!r} not in [1, {MAX_SEGMENTS}]")
    return value


def _amount(data: dict, name: str) -> float:
    return _number(data, name, 0.0, 1e12)


def _flag(data: dict, name: str) -> bool:
    return _field(data, name, bool)


def _optional_count(data: dict, name: str) -> int:
    """A count a sender may leave out (a field newer than some workers): 0 when absent."""
    return _count(data, name) if name in data else 0


def _optional_amount(data: dict, name: str) -> float:
    """An amount a sender may leave out (a field newer than some workers): 0 when absent."""
    return _amount(data, name) if name in data else 0.0


def _wind_latency(data: dict, name: str) -> WindLatency:
    return _record(data, name, WindLatency, lambda m, f: _count(m, f) if f == "n" else _latency(m, f))


# How each field of a status is read: every one checked for type, range and finiteness, and
# required but for ``kites_asleep`` and the contacts' fields (a worker from before them does not send them).
_STATUS_READ = {
    "worker": _name,
    "site": lambda d, n: _text(d, n, optional=False),  # free text (``kites sim --site``)
    "t": _amount,
    "t_send": lambda d, n: _number(d, n, 0, 1e11),
    "kites": lambda d, n: _names(d, n, MAX_LISTED),
    "dt": lambda d, n: _number(d, n, 0.0, 10.0),
    "integrator": lambda d, n: _text(d, n, 64, optional=False),
    "fps": _positive_rate,
    "encoding": _one_of(ENCODINGS),
    "segments": _segments,
    **dict.fromkeys(("steps_per_s", "kite_steps_per_s", "realtime_factor", "step_cost_ms", "publish_cost_ms",
                     "frame_budget_ms", "load", "lag_s", "lag_max_s", "dropped_s", "rest_speed"), _amount),
    **dict.fromkeys(("guard_events", "unrecovered", "frames_sent", "anchors", "kites_added", "kites_removed",
                     "wind_applied", "reconnects", "rejected_total", "kites_unseen", "kites_at_rest",
                     "frames_skipped"), _count),
    "behind": _flag,
    "connected": _flag,
    "guard": _records_by_name(GuardCount, _count),
    "wind": lambda d, n: _vector(d, n, 3, WIND_MAX),
    "wind_latency_ms": _wind_latency,
    "rejected": _rejected,
    "frame_rates": lambda d, n: _record(d, n, FrameRates, _positive_rate),
    "cameras": lambda d, n: _names(d, n, MAX_LISTED),
    "kites_asleep": _optional_count,
    "collisions": lambda d, n: _one_of(("", "within", *CONTACT_MODES))(d, n) if n in d else "",
    "remote_kites": _optional_count,
    "remote_penetrating": lambda d, n: _number(d, n, 0.0, 1.0) if n in d else 0.0,
    "lockstep_group": lambda d, n: _names(d, n, MAX_LISTED) if n in d else (),
    "lockstep_wait_ms": _optional_amount,
    "peers_left": _optional_count,
    "contacts_per_s": _optional_amount,
    "collision_cost_ms": _optional_amount,
}  # fmt: skip


def _report(kind, read: dict, payload):
    """A report of ``kind`` (a worker's or a display's status): every field required and checked by its
    reader in ``read``; fields it does not know are ignored, so a sender may add more."""
    d = _unpack(payload)
    return kind(**{name: reader(d, name) for name, reader in read.items()})


def encode_status(status: Status) -> bytes:
    return _pack(dataclasses.asdict(status))


def decode_status(payload) -> Status:
    """A worker's status: every field required and checked (``_STATUS_READ``); unknown fields are ignored."""
    return _report(Status, _STATUS_READ, payload)


# -- what a display reports ----------------------------------------------------------------------

MAX_VERSIONS = 16  # frame versions a display may say it reads


@dataclass(frozen=True)
class Reception:
    """What arrived at a display over its last ``viewer.link.WINDOW`` seconds, every kite together."""

    frames: int  # arrivals
    fps: float  # frames/s received
    latency_ms: float | None  # mean of arrival - t_send; None without arrivals
    loss: float | None  # 0..1: sequence numbers missing of those expected; None without arrivals
    jitter_ms: float | None  # standard deviation of the intervals between arrivals, weighted by kite
    lost: int  # sequence numbers missing
    expected: int  # sequence numbers spanned


@dataclass(frozen=True)
class WorkerDrawn:
    """What a display draws of one worker."""

    kites: int
    site: str  # of its kites, from their scene entries; "" if they do not say


@dataclass(frozen=True, kw_only=True)
class DisplayStatus:
    """A viewer's report on ``kites/display/<viewer>/status``, every 0.5 s and once as it stops.

    The numbers its HUD shows, for harnesses to read instead of the HUD's text; rates are over
    the period since the last status, totals since the viewer started. docs/wire.md gives each
    field its unit.
    """

    viewer: str  # its name, the key's
    t_send: float  # unix s at the sender
    uptime_s: float  # s since the viewer started
    final: bool  # the last status, sent as the viewer stops
    viser: str  # the viser release serving its page (a client's websocket subprotocol is viser-v<this>)
    frame_versions: tuple[int, ...]  # the frame ``v``s it decodes
    kites: int  # kites drawn now
    meshes: int  # merged meshes drawing them (one per colour)
    kites_seen: int  # distinct kites ever drawn
    workers: dict[str, WorkerDrawn]  # worker -> what is drawn of it
    draws: int  # scene updates pushed to the browsers (a mesh rebuild, or vertices moved)
    draw_hz: float  # scene updates pushed a second
    tick_hz: float  # render loop ticks a second
    decode_load: float  # fraction of a core spent decoding frames
    draw_load: float  # fraction of a core spent drawing them
    clients: int  # browsers (viser clients) connected now
    client_names: tuple[str, ...]  # their names in the key space, ``<viewer>-<n>``
    clients_dropped: int  # browsers dropped as frozen (viewer.watchdog)
    frames_received: int  # frames whose header was good (a segmented frame counts once)
    frames_decoded: int  # of those, decoded and drawn (the rest were overtaken before the render loop took them)
    reception: Reception
    rejected: dict[str, dict[str, int]]  # key (or key shape) -> reason -> messages dropped
    rejected_total: int
    wind: tuple[float, float, float]  # m/s, the wind its wand shows


def _frame_versions(data: dict, name: str) -> tuple[int, ...]:
    value = _field(data, name, list)
    if not 1 <= len(value) <= MAX_VERSIONS or any(type(v) is not int or not 1 <= v < 2**31 for v in value):
        raise Rejected(f"field:{name}", f"expected 1 to {MAX_VERSIONS} positive integers, got {str(value)[:40]}")
    return tuple(value)


def _by_field(readers: dict):
    """A reader for ``_record`` that reads each field with its own reader in ``readers``."""
    return lambda data, name: readers[name](data, name)


_RECEPTION_READ = {"frames": _count, "fps": _amount, "latency_ms": _latency,
                   "loss": lambda d, n: _number(d, n, 0.0, 1.0, True),
                   "jitter_ms": lambda d, n: _number(d, n, 0.0, 1e12, True),
                   "lost": _count, "expected": _count}  # fmt: skip
_WORKER_DRAWN_READ = {"kites": _count, "site": lambda d, n: _name_or_empty(d, n, optional=False)}


# How each field of a display's status is read: every one required, checked for type, range and finiteness.
_DISPLAY_STATUS_READ = {
    "viewer": _name,
    "t_send": lambda d, n: _number(d, n, 0, 1e11),
    "final": _flag,
    "viser": lambda d, n: _text(d, n, 64, optional=False),
    "frame_versions": _frame_versions,
    **dict.fromkeys(("uptime_s", "draw_hz", "tick_hz", "decode_load", "draw_load"), _amount),
    **dict.fromkeys(("kites", "meshes", "kites_seen", "draws", "clients", "clients_dropped", "frames_received",
                     "frames_decoded", "rejected_total"), _count),
    "workers": _records_by_name(WorkerDrawn, _by_field(_WORKER_DRAWN_READ)),
    "client_names": lambda d, n: _names(d, n, MAX_LISTED),
    "reception": lambda d, n: _record(d, n, Reception, _by_field(_RECEPTION_READ)),
    "rejected": _rejected,
    "wind": lambda d, n: _vector(d, n, 3, WIND_MAX),
}  # fmt: skip
_DISPLAY_STATUS_FIELDS = tuple(f.name for f in dataclasses.fields(DisplayStatus))


def encode_display_status(status: DisplayStatus) -> bytes:
    return _pack(dataclasses.asdict(status))


def decode_display_status(payload) -> DisplayStatus:
    """A display's status: every field required and checked (``_DISPLAY_STATUS_READ``); unknown fields are ignored."""
    return _report(DisplayStatus, _DISPLAY_STATUS_READ, payload)


@dataclass(frozen=True)
class Camera:
    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    fov: float  # radians
    look_at: tuple[float, float, float]
    time: float
    aspect: float | None = None  # width / height of the view; None: the sender did not say (older viewers)


MAX_ASPECT = 20.0  # width / height, and its inverse: a view any narrower is not a screen


def encode_camera(position, wxyz, fov: float, look_at, time: float = 0.0, aspect: float | None = None) -> bytes:
    fields = {"position": [float(c) for c in position], "wxyz": [float(c) for c in wxyz], "fov": float(fov),
              "look_at": [float(c) for c in look_at], "time": float(time)}  # fmt: skip
    if aspect is not None:
        fields["aspect"] = float(aspect)
    return _pack(fields)


def decode_camera(payload) -> Camera:
    d = _unpack(payload)
    wxyz = _unit_quaternion(d, "wxyz")
    return Camera(_vector(d, "position", 3, 1e4), wxyz, _number(d, "fov", 1e-3, math.pi),
                  _vector(d, "look_at", 3, 1e4), _number(d, "time", 0, 1e11, True) or 0.0,
                  _number(d, "aspect", 1 / MAX_ASPECT, MAX_ASPECT, optional=True))  # fmt: skip


@dataclass(frozen=True)
class HeadPose:
    """A tracked head (``kites/display/<cave>/head``): where the eyes are and which way they face."""

    position: tuple[float, float, float]  # m, scene coordinates (the point between the eyes)
    wxyz: tuple[float, float, float, float]  # unit quaternion; identity: upright, right ear to +x, looking along +y
    origin: str  # the source: a tracker bridge, a phone, `kites osc`
    time: float  # unix seconds at the source


HEAD_LIMIT = 1e3  # m: a head farther from the origin is not in any room


def encode_head(position, wxyz, origin: str = "", time: float = 0.0) -> bytes:
    return _pack({"position": [float(c) for c in position], "wxyz": [float(c) for c in wxyz], "origin": origin,
                  "time": float(time)})  # fmt: skip


def decode_head(payload) -> HeadPose:
    d = _unpack(payload)
    wxyz = _unit_quaternion(d, "wxyz")
    return HeadPose(_vector(d, "position", 3, HEAD_LIMIT), wxyz, _text(d, "origin"),
                    _number(d, "time", 0, 1e11, True) or 0.0)  # fmt: skip


def encode_map(fields: dict) -> bytes:
    """A versioned map for the payloads that are plain records (scene entries, control, replies)."""
    return _pack(fields)


def decode_map(payload, versions: tuple[int, ...] = FRAME_VERSIONS) -> dict:
    """A map of a version in ``versions`` (by default any this codec writes), unchecked beyond that.

    For plain records (control requests and replies, with ``(VERSION,)``) and for a sender
    rereading its own payloads (``bench.standin`` re-stamps recorded frames).
    """
    return _unpack(payload, versions)


SPEC_ROWS_COLS_LIMIT = 1000  # points per side of a kite a scene entry may claim


@dataclass(frozen=True)
class SceneEntry:
    """A kite's scene entry (``kites/scene/<kite>``): what a display needs to build the kite before its first frame.

    ``spec`` is the map of ``kite.spec.KiteSpec`` fields the worker flies the kite with, as sent
    (a worker sends every field); only its ``rows`` and ``cols`` are checked, since only they
    shape what a display builds. ``planes`` and ``water`` are the world the kite flies in (its
    scene's ``[[planes]]`` and ``[water]``), for a display to draw.
    """

    kite: str  # the name in the key
    worker: str  # the worker flying it; "" if the entry does not say
    site: str  # "" if none
    imagery: str  # the picture on the tail: the entry's own, else its spec's, else ""
    head: tuple[float, float, float] | None  # m, the head's centre; None if the entry does not say
    heading: float | None  # rad about z, the direction the tail points from the head (0: +x)
    spec: dict  # KiteSpec field -> value
    planes: tuple[Plane, ...] | None = None  # what the kite rests on; None if the entry does not say (an older worker)
    water: Water | None = None  # what it floats in; None if none, or the entry does not say

    @property
    def rows(self) -> int | None:
        return self.spec.get("rows")

    @property
    def cols(self) -> int | None:
        return self.spec.get("cols")


def encode_scene_entry(entry: SceneEntry) -> bytes:
    fields = {"kite": entry.kite, "worker": entry.worker, "site": entry.site, "imagery": entry.imagery,
              "spec": entry.spec}  # fmt: skip
    if entry.head is not None:
        fields["head"] = [float(c) for c in entry.head]
    if entry.heading is not None:
        fields["heading"] = float(entry.heading)
    if entry.planes is not None:
        fields["planes"] = [[*(float(c) for c in p.normal), float(p.offset), float(p.friction)] for p in entry.planes]
    if entry.water is not None:
        fields["water"] = _water_map(entry.water)
    return _pack(fields)


def decode_scene_entry(payload, kite: str) -> SceneEntry:
    """The scene entry stored under ``kites/scene/<kite>``, checked field by field (the storage and the viewer both).

    The entry's own ``kite`` field, when it has one, must be ``kite``. ``worker`` and ``site``
    are names or empty, ``head`` three finite numbers, ``heading`` a finite angle, ``imagery``
    a short string, ``spec`` a map whose ``rows`` and ``cols`` (if given) are integers from 1
    to ``SPEC_ROWS_COLS_LIMIT``; ``planes`` and ``water``, if given, as ``_planes`` and
    ``_water`` check them.
    """
    d = _unpack(payload)
    name = _name(d, "kite", optional=True)
    if name is not None and name != kite:
        raise Rejected("field:kite", f"{name!r} under the key of {kite!r}")
    worker, site = _name_or_empty(d, "worker"), _name_or_empty(d, "site")
    head = _vector(d, "head", 3, POSITION_LIMIT, optional=True)
    heading = _number(d, "heading", -100.0, 100.0, optional=True)
    spec = _field(d, "spec", dict, optional=True) or {}
    for side in ("rows", "cols"):
        value = spec.get(side)
        if value is not None and (type(value) is not int or not 1 <= value <= SPEC_ROWS_COLS_LIMIT):
            raise Rejected("field:spec", f"{side} must be an integer in [1, {SPEC_ROWS_COLS_LIMIT}], got {value!r}")
    imagery = _text(d, "imagery") or _text(spec, "imagery")
    return SceneEntry(kite, worker, site, imagery, head, heading, spec, _planes(d), _water(d))


UNIT_TOLERANCE = 1e-3  # a plane's normal on the wire: its length within this of 1


def _planes(d: dict) -> tuple[Plane, ...] | None:
    """An entry's ``planes``: at most MAX_PLANES arrays [nx, ny, nz, offset, friction], the normal of length 1
    (within UNIT_TOLERANCE; it is normalised), the offset within +-POSITION_LIMIT m, the friction 0 to
    FRICTION_MAX. None if the entry has none."""
    value = _field(d, "planes", (list, tuple), optional=True)
    if value is None:
        return None
    if len(value) > MAX_PLANES:
        raise Rejected("shape", f"planes has {len(value)} entries, at most {MAX_PLANES}")
    planes = []
    for i, row in enumerate(value):
        if not isinstance(row, (list, tuple)):
            raise Rejected("field:planes", f"planes[{i}] of type {type(row).__name__}, not [nx, ny, nz, offset, mu]")
        nx, ny, nz, offset, friction = _vector({"planes": row}, "planes", 5, POSITION_LIMIT)
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if abs(norm - 1) > UNIT_TOLERANCE:
            raise Rejected("range:planes", f"planes[{i}]'s normal has length {norm:.6g}, not 1")
        if not 0 <= friction <= FRICTION_MAX:
            raise Rejected("range:planes", f"planes[{i}]'s friction {friction!r} not in [0, {FRICTION_MAX:g}]")
        scale = 1.0 if abs(norm - 1) < 1e-12 else norm  # a worker's unit normal as sent, to the bit
        planes.append(Plane((nx / scale, ny / scale, nz / scale), offset, friction))
    return tuple(planes)


WATER_FIELDS = ("level", "density", "current", "drag", "layer", "waves")
WAVE_FIELDS = ("amplitude", "wavelength", "direction", "phase")


def _water_map(sea: Water) -> dict:
    return {"level": sea.level, "density": sea.density, "current": [float(c) for c in sea.current], "drag": sea.drag,
            "layer": sea.layer, "waves": [{"amplitude": w.amplitude, "wavelength": w.wavelength,
                                           "direction": [float(c) for c in w.direction], "phase": w.phase}
                                          for w in sea.waves]}  # fmt: skip


def _water(d: dict) -> Water | None:
    """An entry's ``water``: a map of every WATER_FIELDS (``current`` 3 numbers, ``layer`` a number or nil for
    kite.water's default, ``waves`` at most MAX_WAVES maps of every WAVE_FIELDS, ``direction`` 2 numbers), each
    finite and in kite.water's ranges (checked there, by ``water`` and ``wave``); reasons name the field as
    ``water.<field>`` or ``water.waves.<field>``. Keys it does not know are ignored (a later worker's). None if
    the entry has none."""
    value = _field(d, "water", dict, optional=True)
    if value is None:
        return None
    sea = {f"water.{k}": v for k, v in value.items()}
    numbers = {k: _number(sea, f"water.{k}", -math.inf, math.inf) for k in ("level", "density", "drag")}
    layer = _number(sea, "water.layer", -math.inf, math.inf, optional=True)  # nil: kite.water's default
    if layer is not None:
        numbers["layer"] = layer
    current = _vector(sea, "water.current", 3, math.inf)
    waves_value = _field(sea, "water.waves", (list, tuple))
    if len(waves_value) > MAX_WAVES:
        raise Rejected("shape", f"water.waves has {len(waves_value)} entries, at most {MAX_WAVES}")
    waves = []
    for i, one in enumerate(waves_value):
        if not isinstance(one, dict):
            raise Rejected("field:water.waves", f"waves[{i}] of type {type(one).__name__}, not a map")
        w = {f"water.waves.{k}": v for k, v in one.items()}
        amplitude, wavelength, phase = (_number(w, f"water.waves.{k}", -math.inf, math.inf)
                                        for k in ("amplitude", "wavelength", "phase"))  # fmt: skip
        direction = _vector(w, "water.waves.direction", 2, math.inf)
        try:
            checked = wave(amplitude, wavelength, direction, phase)
        except ValueError as e:
            field, _, reason = str(e).partition(": ")
            raise Rejected(f"range:water.waves.{field}", f"waves[{i}]: {reason}") from None
        if abs(math.hypot(*direction) - 1) < 1e-12:  # a worker's unit direction as sent, to the bit
            checked = dataclasses.replace(checked, direction=direction)
        waves.append(checked)
    try:
        return water(current=current, waves=tuple(waves), **numbers)
    except ValueError as e:
        field, _, reason = str(e).partition(": ")
        raise Rejected(f"range:water.{field}", reason) from None


# -- replayed samples ----------------------------------------------------------------------------
# `kites replay` sends each recorded payload byte for byte, and says what it is in the sample's
# attachment: {"v": 1, "replay": shift}, shift the seconds between the recording and now (the replay's
# send time minus the sample's recorded arrival), so that a receiver adds it to a payload's own clock
# (a frame's t_send) and reads latencies as they were live, not hours old.


def encode_replay(shift: float) -> bytes:
    return _pack({"replay": float(shift)})


def replay_shift(attachment) -> float:
    """The shift a replayed sample's attachment gives, s; 0.0 for a live sample (no attachment) or one unreadable."""
    if attachment is None:
        return 0.0
    try:
        shift = _unpack(attachment.to_bytes() if hasattr(attachment, "to_bytes") else attachment).get("replay")
    except Rejected:
        return 0.0
    return float(shift) if type(shift) in (int, float) and math.isfinite(shift) and abs(shift) < 1e11 else 0.0


# -- contacts between workers (kite/collide.py, sim/contacts.py) ---------------------------------
# kites/contact/<worker>: every frame of a worker whose scene has [collisions] mode "async" or
# "sync", a ContactHeader: its kites' boxes, and the workers it sends its kites' states to.
# kites/contact/<worker>/<peer>: the states (positions and velocities, float32) of its kites whose
# boxes come near the peer's, in groups of one shape, with what a contact needs of them.

CONTACT_MODES = ("async", "sync")
MAX_CONTACT_KITES = 4096  # kites a header or a states message may carry
SPEED_LIMIT = 300.0  # m/s: the guard's blow-up speed (KiteSpec.blowup_speed's default)


@dataclass(frozen=True, eq=False)
class ContactHeader:
    worker: str
    mode: str  # one of CONTACT_MODES
    n: int  # the sender's frame counter
    time: float  # unix s at the sender, when its kites were where they are
    kites: tuple[str, ...]
    boxes: np.ndarray  # (K, 6) float32: each kite's box, min x y z then max x y z, m
    near: tuple[str, ...]  # the workers it sends its kites' states to with this frame


@dataclass(frozen=True, eq=False)
class ContactGroup:
    rows: int
    cols: int
    thickness: float  # m
    inv_mass: float  # 1/kg of a free point (every point of a kite weighs the same)
    pinned: tuple[int, ...]  # point indices held by their anchors (not moved by a contact)
    kites: tuple[str, ...]
    x: np.ndarray  # (K, 3, N) float32, m
    v: np.ndarray  # (K, 3, N) float32, m/s


@dataclass(frozen=True, eq=False)
class ContactStates:
    worker: str
    n: int  # the frame the states are of, on the shared clock (sim.contacts.Neighbours.frame)
    time: float
    groups: tuple[ContactGroup, ...]


def _array(data: dict, name: str, shape: tuple[int, ...], limit: float) -> np.ndarray:
    raw = _field(data, name, bytes)
    size = int(np.prod(shape))
    if len(raw) != 4 * size:
        raise Rejected("shape", f"{name} has {len(raw)} bytes, expected {4 * size} for {shape}")
    a = np.frombuffer(raw, "<f4").reshape(shape)
    if not np.all(np.isfinite(a)):
        raise Rejected(f"non-finite:{name}", "a non-finite entry")
    if a.size and float(np.abs(a).max()) > limit:
        raise Rejected(f"range:{name}", f"an entry beyond +-{limit:g}")
    return a


def encode_contact_header(worker: str, mode: str, n: int, time: float, kites, boxes, near) -> bytes:
    return _pack({"worker": worker, "mode": mode, "n": int(n), "time": float(time), "kites": list(kites),
                  "boxes": np.ascontiguousarray(boxes, "<f4").tobytes(), "near": list(near)})  # fmt: skip


def decode_contact_header(payload) -> ContactHeader:
    d = _unpack(payload)
    kites = _names(d, "kites", MAX_CONTACT_KITES)
    boxes = _array(d, "boxes", (len(kites), 6), POSITION_LIMIT)
    if np.any(boxes[:, :3] > boxes[:, 3:]):
        raise Rejected("range:boxes", "a box whose min is above its max")
    mode = _one_of(CONTACT_MODES)(d, "mode")
    return ContactHeader(_name(d, "worker"), mode, _count(d, "n"), _number(d, "time", 0, 1e11), kites, boxes,
                         _names(d, "near", MAX_CONTACT_KITES))  # fmt: skip


def encode_contact_states(worker: str, n: int, time: float, groups) -> bytes:
    return _pack({"worker": worker, "n": int(n), "time": float(time), "groups": [
        {"rows": g.rows, "cols": g.cols, "thickness": float(g.thickness), "inv_mass": float(g.inv_mass),
         "pinned": [int(i) for i in g.pinned], "kites": list(g.kites),
         "x": np.ascontiguousarray(g.x, "<f4").tobytes(), "v": np.ascontiguousarray(g.v, "<f4").tobytes()}
        for g in groups]})  # fmt: skip


def _contact_group(g) -> ContactGroup:
    if not isinstance(g, dict):
        raise Rejected("field:groups", f"an entry of type {type(g).__name__}")
    rows, cols = _count(g, "rows"), _count(g, "cols")
    if not (2 <= rows and 3 <= cols and rows * cols <= MAX_POINTS):
        raise Rejected("range:rows", f"a {rows} x {cols} grid")
    kites = _names(g, "kites", MAX_CONTACT_KITES)
    n = rows * cols
    if len(kites) * n > 64 * MAX_POINTS:
        raise Rejected("too-large", f"{len(kites)} kites of {n} points")
    pinned = _field(g, "pinned", list)
    if len(pinned) > n or any(type(i) is not int or not 0 <= i < n for i in pinned) or len(set(pinned)) != len(pinned):
        raise Rejected("range:pinned", "must be distinct point indices of the grid")
    shape = (len(kites), 3, n)
    x, v = _array(g, "x", shape, POSITION_LIMIT), _array(g, "v", shape, SPEED_LIMIT)
    return ContactGroup(rows, cols, _number(g, "thickness", 1e-6, 1.0), _number(g, "inv_mass", 1e-6, 1e9),
                        tuple(pinned), kites, x, v)  # fmt: skip


def decode_contact_states(payload) -> ContactStates:
    d = _unpack(payload)
    groups = _field(d, "groups", list)
    if len(groups) > 64:
        raise Rejected("shape", f"groups has {len(groups)} entries, at most 64")
    return ContactStates(_name(d, "worker"), _count(d, "n"), _number(d, "time", 0, 1e11),
                         tuple(_contact_group(g) for g in groups))  # fmt: skip
