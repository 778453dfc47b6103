"""The kite model as the kernels see it: one table of every parameter, geometry field and force.

Both tiers of kernels read only what is declared here, and everything that describes their
inputs is derived from these tables:

- ``PARAMS``: the scalars of a call, packed by ``pack_params`` into one array of the batch's
  dtype (so float32 arithmetic stays float32); the reference tier reads it by the ``P_*``
  offsets below, the C tier as ``struct params``, whose fields ``c_header`` writes from this
  table and whose layout ``kite.native`` checks against ``param_offsets`` when it loads.
- ``GEOMETRY``: the per-point, per-spring and per-triangle arrays of a spec, built by
  ``geometry`` into the reference tier's named ``Geometry`` and by ``block_geometry`` into
  the C tier's ``struct geometry`` (points renumbered across the width, springs and triangles
  grouped by their lowest point; see kite/native/verlet_block.h).
- ``FORCES``: each force, the loop it runs in, what it reads, when a scene uses it, and what
  one evaluation costs in each tier (``step_cost``, for ``kites bench capacity``).

Adding a force: see ARCHITECTURE.md's physics section (this table, one function and its
Jacobian in kite/forces.py, one block in kite/native/forces.h).
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from kite.planes import MAX_PLANES, Plane
from kite.spec import KiteSpec
from kite.topology import Topology
from kite.water import MAX_WAVES, WAVE_PARAMS, Water

LANES = 64  # kites per block in the fast tier: 64 float32 lanes keep a block (1 MB) in this core's L2


@dataclass(frozen=True)
class Call:
    """What a call of the kernels is given beyond the spec: its step, the wind, the planes and the water."""

    dt: float  # s
    wind: tuple[float, float, float]  # m/s
    cg_tol: float  # implicit_euler: the relative residual at which CG stops
    planes: tuple[Plane, ...] = ()  # at most MAX_PLANES
    water: Water | None = None  # kite/water.py
    wave_time: float = 0.0  # s: the wave clock at the call's start (the kernels count from 0 within a call)


def _planes(spec: KiteSpec, call: Call) -> list[float]:
    """(4 MAX_PLANES,) each plane's normal and offset, zeros past the last."""
    out = [0.0] * (4 * MAX_PLANES)
    for q, plane in enumerate(call.planes):
        out[4 * q : 4 * q + 4] = [*plane.normal, plane.offset]
    return out


def _friction(spec: KiteSpec, call: Call) -> list[float]:
    return [plane.friction for plane in call.planes] + [0.0] * (MAX_PLANES - len(call.planes))


def _water(spec: KiteSpec, call: Call, value: Callable[[KiteSpec, Water], float | tuple[float, ...]], size: int = 1):
    if call.water is None:
        return 0.0 if size == 1 else (0.0,) * size
    return value(spec, call.water)


def _waves(spec: KiteSpec, call: Call) -> list[float]:
    return [0.0] * (WAVE_PARAMS * MAX_WAVES) if call.water is None else call.water.params(call.wave_time)


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    value: Callable[[KiteSpec, Call], float | tuple[float, ...]]
    doc: str
    size: int = 1


PARAMS: tuple[Param, ...] = (
    Param("h", "s", lambda s, c: c.dt, "the step"),
    Param("half_h", "s", lambda s, c: c.dt / 2, "dt / 2"),
    Param("sixth_h", "s", lambda s, c: c.dt / 6, "dt / 6"),
    Param("half_h2", "s^2", lambda s, c: c.dt * c.dt / 2, "dt^2 / 2"),
    Param("mu_w", "N s/m^3", lambda s, c: s.wind_coefficient, "the wind's pressure coefficient"),
    Param("wind_k", "N s/m^3", lambda s, c: s.wind_coefficient / 6, "mu_w / 6: per corner, on a raw (2 x area) normal"),
    Param("mu_d", "N s/m", lambda s, c: s.mu_drag, "viscous drag per point"),
    Param("relative", "", lambda s, c: float(s.relative_air), "1 if the drag acts on the velocity relative to the air"),
    Param(
        "drag_wind",
        "N",
        lambda s, c: tuple(s.mu_drag * w for w in c.wind) if s.relative_air else (0.0,) * 3,
        "mu_d w: the relative drag's push by the air, 0 in the paper's air",
        3,
    ),
    Param("mu_t", "N s/m^3", lambda s, c: s.mu_skin, "skin friction, 0 in the paper's air"),
    Param("skin_k", "N s/m^3", lambda s, c: s.mu_skin / 6, "mu_t / 6: per corner, on a raw (2 x area) normal"),
    Param("g", "m/s^2", lambda s, c: (0.0, 0.0, -s.gravity), "gravity", 3),
    Param("wind", "m/s", lambda s, c: c.wind, "the wind's velocity", 3),
    Param("damped", "", lambda s, c: float(s.spring_damping > 0), "1 if the springs have damping"),
    Param("one", "", lambda s, c: 1.0, "1 in the batch's dtype"),
    Param("third", "", lambda s, c: 1.0 / 3.0, "1/3 in the batch's dtype"),
    Param("two", "", lambda s, c: 2.0, "2 in the batch's dtype"),
    Param("cg_tol", "", lambda s, c: c.cg_tol, "implicit_euler: CG's relative residual"),
    Param("n_planes", "", lambda s, c: float(len(c.planes)), "how many planes the points rest on"),
    Param(
        "planes",
        "m",
        _planes,
        "each plane's unit normal and offset (n . x = offset), MAX_PLANES of them",
        4 * MAX_PLANES,
    ),
    Param("friction", "", _friction, "each plane's Coulomb coefficient", MAX_PLANES),
    Param("water", "", lambda s, c: float(c.water is not None), "1 if the kites fly over (or in) water"),
    Param("level", "m", lambda s, c: _water(s, c, lambda s, w: w.level), "the water's still level"),
    Param("crest", "m", lambda s, c: _water(s, c, lambda s, w: w.crest), "the highest the surface reaches"),
    Param(
        "buoyancy",
        "m/s^2",
        lambda s, c: _water(s, c, lambda s, w: s.gravity * w.density / s.material_density),
        "g rho_water / rho_material: a wet point's lift per kg",
    ),
    Param("water_drag", "1/s", lambda s, c: _water(s, c, lambda s, w: w.drag), "a wet point's drag rate in water"),
    Param(
        "inv_layer",
        "1/m",
        lambda s, c: _water(s, c, lambda s, w: 1.0 / (w.layer or s.material_thickness)),
        "1 / the wetting layer (the tail's thickness unless the water sets one)",
    ),
    Param(
        "inv_afloat",
        "1/m",
        lambda s, c: _water(
            s, c, lambda s, w: max(1.0, w.density / s.material_density) / (w.layer or s.material_thickness)
        ),
        "1 / the depth a floating point sinks to (the layer for a material that sinks): where the air lets go",
    ),
    Param("current", "m/s", lambda s, c: _water(s, c, lambda s, w: w.current, 3), "the current", 3),
    Param("n_waves", "", lambda s, c: 0.0 if c.water is None else float(len(c.water.waves)), "how many waves"),
    Param(
        "waves",
        "",
        _waves,
        "per wave: k d_x, k d_y (1/m), A (m), omega (1/s), the phase at the call's start (rad), k (1/m), "
        "A omega d_x, A omega d_y, A omega (m/s) (kite/water.py's Water.params)",
        WAVE_PARAMS * MAX_WAVES,
    ),
    Param("tiny", "m^2/s^2", lambda s, c: 1e-30, "a squared speed below any that matters: no division by zero"),
    Param("stretch", "", lambda s, c: s.blowup_stretch, "a spring longer than this many rest lengths is a blow-up"),
    Param("speed", "m/s", lambda s, c: s.blowup_speed, "a point faster than this is a blow-up"),
)


def _offsets(sizes: list[tuple[str, int]]) -> dict[str, int]:
    out, at = {}, 0
    for name, size in sizes:
        out[name] = at
        at += size
    return out


PARAM_OFFSET = _offsets([(p.name, p.size) for p in PARAMS])
N_PARAMS = sum(p.size for p in PARAMS)

# The reference tier's offsets into the params array: numba compiles module-level ints as
# constants, so the kernels index ``p[P_H]`` and pay nothing for the lookup.
P_H = PARAM_OFFSET["h"]
P_HALF_H = PARAM_OFFSET["half_h"]
P_SIXTH_H = PARAM_OFFSET["sixth_h"]
P_HALF_H2 = PARAM_OFFSET["half_h2"]
P_MU_W = PARAM_OFFSET["mu_w"]
P_WIND_K = PARAM_OFFSET["wind_k"]
P_MU_D = PARAM_OFFSET["mu_d"]
P_RELATIVE = PARAM_OFFSET["relative"]
P_DRAG_WIND = PARAM_OFFSET["drag_wind"]
P_MU_T = PARAM_OFFSET["mu_t"]
P_SKIN_K = PARAM_OFFSET["skin_k"]
P_G = PARAM_OFFSET["g"]
P_WIND = PARAM_OFFSET["wind"]
P_DAMPED = PARAM_OFFSET["damped"]
P_ONE = PARAM_OFFSET["one"]
P_THIRD = PARAM_OFFSET["third"]
P_TWO = PARAM_OFFSET["two"]
P_CG_TOL = PARAM_OFFSET["cg_tol"]
P_N_PLANES = PARAM_OFFSET["n_planes"]
P_PLANES = PARAM_OFFSET["planes"]
P_FRICTION = PARAM_OFFSET["friction"]
P_WATER = PARAM_OFFSET["water"]
P_LEVEL = PARAM_OFFSET["level"]
P_CREST = PARAM_OFFSET["crest"]
P_BUOYANCY = PARAM_OFFSET["buoyancy"]
P_WATER_DRAG = PARAM_OFFSET["water_drag"]
P_INV_LAYER = PARAM_OFFSET["inv_layer"]
P_INV_AFLOAT = PARAM_OFFSET["inv_afloat"]
P_CURRENT = PARAM_OFFSET["current"]
P_N_WAVES = PARAM_OFFSET["n_waves"]
P_WAVES = PARAM_OFFSET["waves"]
P_TINY = PARAM_OFFSET["tiny"]
P_STRETCH = PARAM_OFFSET["stretch"]
P_SPEED = PARAM_OFFSET["speed"]


def pack_params(spec: KiteSpec, call: Call, dtype) -> np.ndarray:
    """(N_PARAMS,) the params of ``call`` in ``dtype``, laid out by ``PARAM_OFFSET``."""
    p = np.zeros(N_PARAMS)
    for param in PARAMS:
        at = PARAM_OFFSET[param.name]
        p[at : at + param.size] = param.value(spec, call)
    return p.astype(dtype)


# -- geometry ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One geometry array. ``per``: "point", "spring", "triangle" or "pin" (one row each);
    ``kind``: "real" (the batch's dtype) or "index" (int64 point indices)."""

    name: str
    per: str
    kind: str
    unit: str
    value: Callable[[KiteSpec, Topology], np.ndarray]
    doc: str


GEOMETRY: tuple[Field, ...] = (
    Field("springs", "spring", "index", "", lambda s, t: t.springs, "(S, 2) the points a spring joins"),
    Field("rest", "spring", "real", "m", lambda s, t: t.rest_length, "rest length"),
    Field("k", "spring", "real", "N/m", lambda s, t: t.stiffness, "stiffness"),
    Field("c", "spring", "real", "N s/m", lambda s, t: np.full(len(t.springs), s.spring_damping), "damping"),
    Field("tris", "triangle", "index", "", lambda s, t: t.triangles, "(T, 3) corners, counter-clockwise at rest"),
    Field("mass", "point", "real", "kg", lambda s, t: t.mass, "mass"),
    Field("inv_mass", "point", "real", "1/kg", lambda s, t: t.inv_mass, "1 / mass, 0 for a pinned point"),
    Field("pinned", "pin", "index", "", lambda s, t: t.pinned, "the pinned points"),
)
REAL_FIELDS = tuple(f for f in GEOMETRY if f.kind == "real")

# The reference tier's geometry: every field, plus the layout its loops walk: the springs'
# ends apart (si, sj) and the runs of springs and triangles whose points advance by one
# (``runs``), which let LLVM vectorize those loops.
Geometry = namedtuple("Geometry", [f.name for f in GEOMETRY] + ["si", "sj", "spring_runs", "tri_runs"])


def runs(index_columns: np.ndarray) -> np.ndarray:
    """Maximal runs over rows where every column advances by one: (R, 1 + C + 1) int64.

    Each row is (first row, first value of each column, length).
    """
    cols = np.asarray(index_columns, np.int64)
    if len(cols) == 0:
        return np.zeros((0, cols.shape[1] + 2), np.int64)
    step = np.all(np.diff(cols, axis=0) == 1, axis=1)
    starts = np.concatenate([[0], np.nonzero(~step)[0] + 1])
    lengths = np.diff(np.concatenate([starts, [len(cols)]]))
    return np.column_stack([starts, cols[starts], lengths]).astype(np.int64)


def _field_values(spec: KiteSpec, topo: Topology, dtype) -> dict[str, np.ndarray]:
    values = {}
    for f in GEOMETRY:
        a = np.asarray(f.value(spec, topo))
        values[f.name] = np.ascontiguousarray(a, dtype if f.kind == "real" else np.int64)
    return values


def geometry(spec: KiteSpec, topo: Topology, dtype) -> Geometry:
    """The reference tier's ``Geometry`` of ``spec`` in ``dtype``."""
    v = _field_values(spec, topo, dtype)
    springs = v["springs"]
    return Geometry(
        **v, si=np.ascontiguousarray(springs[:, 0]), sj=np.ascontiguousarray(springs[:, 1]),
        spring_runs=runs(springs), tri_runs=runs(v["tris"]),
    )  # fmt: skip


# The C tier's geometry: counts, then the layout (kernel point i is kite point perm[i];
# spring s, with soff[i] <= s < soff[i + 1], joins i to sj[s] > i; triangles likewise by
# their lowest point, toff and tris; pk the pinned points), then every real field in the
# kernel's order. ``c_header`` writes the struct from these names, in this order.
BLOCK_COUNTS = ("n", "n_pinned")
BLOCK_INDEX = ("perm", "soff", "sj", "toff", "tris", "pk")
BLOCK_FIELDS = BLOCK_COUNTS + BLOCK_INDEX + tuple(f.name for f in REAL_FIELDS)
BLOCK_RECORD = np.dtype([(name, np.int64 if name in BLOCK_COUNTS else np.uint64) for name in BLOCK_FIELDS])


@dataclass(frozen=True, eq=False)
class BlockGeometry:
    """The C tier's geometry: its arrays, and ``record``, the ``struct geometry`` pointing at them."""

    arrays: dict[str, np.ndarray]
    record: np.ndarray  # (1,) of BLOCK_RECORD

    @property
    def address(self) -> int:
        return self.record.ctypes.data


def block_geometry(spec: KiteSpec, topo: Topology, dtype) -> BlockGeometry:
    """The C tier's geometry of ``spec`` in ``dtype``: points across the width first, springs
    and triangles grouped by their lowest point, every real field in that order."""
    v = _field_values(spec, topo, dtype)
    n = topo.n_points
    r, c = np.divmod(np.arange(n), topo.cols)
    perm = np.lexsort((r, c))
    order_of = np.empty(n, np.int64)
    order_of[perm] = np.arange(n)
    ends = order_of[v["springs"]]
    lo, hi = ends.min(axis=1), ends.max(axis=1)  # a spring's force is the same seen from either end
    by_spring = np.lexsort((hi, lo))
    tris = order_of[v["tris"]]  # corner order kept: it sets the normal's side
    first = tris.min(axis=1)
    by_tri = np.argsort(first, kind="stable")
    order = {"point": perm, "spring": by_spring, "triangle": by_tri}
    arrays = {
        "perm": perm.astype(np.int64),
        "soff": np.searchsorted(lo[by_spring], np.arange(n + 1)).astype(np.int64),
        "sj": np.ascontiguousarray(hi[by_spring]),
        "toff": np.searchsorted(first[by_tri], np.arange(n + 1)).astype(np.int64),
        "tris": np.ascontiguousarray(tris[by_tri]),
        "pk": order_of[v["pinned"]],
    }
    for f in REAL_FIELDS:
        arrays[f.name] = np.ascontiguousarray(v[f.name][order[f.per]])
    record = np.zeros(1, BLOCK_RECORD)
    record["n"], record["n_pinned"] = n, len(arrays["pk"])
    for name in BLOCK_INDEX + tuple(f.name for f in REAL_FIELDS):
        record[name] = arrays[name].ctypes.data
    return BlockGeometry(arrays, record)


# -- forces ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Force:
    """One force: the loop it runs in (``per``), the params and geometry fields it reads,
    whether a scene uses it (``used(spec, call)``; a force a scene does not use is not
    evaluated), and what one evaluation costs per item in each tier: (flops, words loaded or
    stored), per lane in the fast tier, counted from the loops as they execute (an FMA two
    flops, a square root or a division one), ``repeat(call)`` times an item. Keep the costs in
    step with kite/forces.py and kite/native/forces.h.

    The planes are a row too, though not a force: the projection after each step
    (kite/planes.py), per point and plane, in both tiers."""

    name: str
    per: str
    params: tuple[str, ...]
    fields: tuple[str, ...]
    used: Callable[[KiteSpec, Call], bool]
    cost: dict[str, tuple[int, int]]
    repeat: Callable[[Call], int] = lambda c: 1


FORCES: tuple[Force, ...] = (
    Force("gravity", "point", ("g",), ("mass",), lambda s, c: True, {"reference": (3, 4), "fast": (3, 0)}),
    Force("drag", "point", ("mu_d",), (), lambda s, c: True, {"reference": (6, 3), "fast": (6, 3)}),
    # mu_d w: a constant per point, folded into the fast tier's broadcast of m g (a scalar add a point)
    Force(
        "drag_wind", "point", ("relative", "drag_wind"), (), lambda s, c: s.relative_air,
        {"reference": (3, 6), "fast": (0, 0)},
    ),
    Force("spring", "spring", ("one",), ("k", "rest"), lambda s, c: True, {"reference": (27, 29), "fast": (19, 9)}),
    Force(
        "spring_damping", "spring", ("damped",), ("c",), lambda s, c: s.spring_damping > 0,
        {"reference": (19, 19), "fast": (11, 3)},
    ),
    # wind and skin friction run in one loop over the triangles (kite/forces.py's ``wind``): the
    # reference tier's adds the skin friction's 7 flops always (a branch cost more than it saved),
    # the fast tier's only in its sweep with skin friction
    Force(
        "wind", "triangle", ("wind_k", "skin_k", "wind", "third"), (),
        lambda s, c: s.wind_coefficient > 0 or s.mu_skin > 0,  # the loop runs for either
        {"reference": (68, 48), "fast": (51, 30)},
    ),
    Force(
        "skin_friction", "triangle", ("skin_k", "mu_t", "wind", "third"), (), lambda s, c: s.mu_skin > 0,
        {"reference": (0, 0), "fast": (7, 0)},
    ),
    # the water, per point: above every crest a compare; below, per wave a phase, a sine and cosine
    # (the fast tier's polynomial, float32: 25 flops), the orbital velocity's decay, and the force
    Force(
        "water", "point",
        ("water", "level", "crest", "buoyancy", "water_drag", "inv_layer", "inv_afloat", "current", "n_waves",
         "waves", "mu_d", "drag_wind"),
        ("mass",), lambda s, c: c.water is not None,
        {"reference": (24, 10), "fast": (24, 6)},
    ),
    Force(
        "waves", "point", ("waves",), (), lambda s, c: c.water is not None and len(c.water.waves) > 0,
        {"reference": (40, 9), "fast": (44, 0)}, lambda c: len(c.water.waves) if c.water is not None else 0,
    ),
    # the planes' cost when a point touches (the fast tier: a general plane's; a horizontal one
    # takes about half, and a vector of lanes none of which is below a plane 6 flops)
    Force(
        "planes", "point", ("n_planes", "planes", "friction", "tiny"), ("inv_mass",), lambda s, c: len(c.planes) > 0,
        {"reference": (48, 12), "fast": (46, 0)}, lambda c: len(c.planes),
    ),
)  # fmt: skip

# What the verlet update itself costs per point, beside the forces: the division by the mass,
# the kicks and the compensated move (reference: ``integrators._step_verlet``; fast: the
# update at the end of a point in verlet_block.h's sweep).
VERLET_UPDATE_COST = {"reference": (36, 43), "fast": (30, 27)}
# The fast tier's 1 / |d| (a spring) and 1 / |n| (a triangle): from the estimate and a Newton
# step in float32 (5 flops), a square root and a division in float64 (2).
FAST_RSQRT_FLOPS = {True: 5, False: 2}

for _force in FORCES:  # the table names only what it declares
    assert set(_force.params) <= set(PARAM_OFFSET), _force.name
    assert set(_force.fields) <= {f.name for f in GEOMETRY}, _force.name
    assert _force.per in ("point", "spring", "triangle") and set(_force.cost) == {"reference", "fast"}, _force.name


def step_cost(
    spec: KiteSpec, topo: Topology, tier: str, itemsize: int = 4, fast_rsqrt: bool = True, planes: int = 0
) -> tuple[int, int]:
    """(flops, bytes) of one verlet step of one kite of ``spec`` in ``tier`` ("reference" or
    "fast") among ``planes`` planes: the forces the spec uses and the update, as their loops
    execute them. Bytes are the loads and stores the loops issue (``itemsize`` each), what the
    core moves to and from L1/L2; the fast tier's copies into and out of a block, once a call,
    are not counted."""
    call = Call(dt=0.0, wind=(0.0, 0.0, 0.0), cg_tol=0.0, planes=(Plane((0.0, 0.0, 1.0), 0.0),) * planes)
    count = {"point": topo.n_points, "spring": len(topo.springs), "triangle": len(topo.triangles)}
    flops, words = (n * topo.n_points for n in VERLET_UPDATE_COST[tier])
    for force in FORCES:
        if force.used(spec, call):
            f, w = force.cost[tier]
            if tier == "fast" and force.name in ("spring", "wind"):
                f += FAST_RSQRT_FLOPS[fast_rsqrt]
            flops += f * count[force.per] * force.repeat(call)
            words += w * count[force.per] * force.repeat(call)
    return flops, words * itemsize


# -- the C tier's declarations -------------------------------------------------------------


def param_offsets() -> list[int]:
    """Each param's byte offset in ``struct params`` of one ``real``, in ``PARAMS`` order: for
    the layout check against the compiled library (times the real's size)."""
    return [PARAM_OFFSET[p.name] for p in PARAMS]


def c_header() -> str:
    """kite/native's ``model.h``: X-macros listing the params and geometry fields, from which
    verlet_block.h declares ``struct params`` and ``struct geometry`` and the library reports
    their layout (``kites_layout``), written from these tables."""
    params = " ".join(f"SCALAR({p.name})" if p.size == 1 else f"VECTOR({p.name}, {p.size})" for p in PARAMS)
    counts = " ".join(f"COUNT({name})" for name in BLOCK_COUNTS)
    index = " ".join(f"INDEX({name})" for name in BLOCK_INDEX)
    real = " ".join(f"REAL({f.name})" for f in REAL_FIELDS)
    docs = "\n".join(f" *   {p.name}[{p.size}] ({p.unit or '1'}): {p.doc}" for p in PARAMS)
    fields = "\n".join(f" *   {f.name} (per {f.per}, {f.unit or '1'}): {f.doc}" for f in REAL_FIELDS)
    return f"""/* Written by kite/model.py (c_header) from its tables: edit those, not this file.
 * params, one real each unless sized:
{docs}
 * geometry's real fields, in the kernel's order:
{fields}
 */
#define KITES_LANES {LANES}
#define KITES_MAX_WAVES {MAX_WAVES}
#define KITES_WAVE_PARAMS {WAVE_PARAMS}
#define KITES_PARAMS(SCALAR, VECTOR) {params}
#define KITES_GEOMETRY(COUNT, INDEX, REAL) {counts} {index} {real}
"""
