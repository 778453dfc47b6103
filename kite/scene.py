"""Scene files: which kites fly where, under which wind, stepped how. TOML, parsed once into frozen dataclasses.

A scene file has four tables; only ``[[kites]]`` is required::

    [scene]
    name = "default"          # [A-Za-z0-9_-]{1,64}; default: the file name without .toml
    integrator = "verlet"     # one of kite.stability.INTEGRATORS; default "verlet"
    dt = "auto"               # "auto" or seconds, 1e-6 <= dt <= 0.05; default "auto"
    dtype = "float32"         # float32 | float64; default "float32"
    fps = 60                  # display rate, frames/s, 1 <= fps <= 240; default 60

    [wind]                    # default: no wind
    velocity = [3.0, 0.0, 0.0]   # m/s, 3 finite numbers, each |v| <= 100
    # or: direction = [1, 0, 0] (any length but zero; it is normalised) and speed = 3.0 (0..100 m/s)
    turn_period = 40.0           # s a turn about z, 1 .. 3600 either way (negative: clockwise); default: none

    [kite]                    # spec overrides for every kite
    preset = "default"        # a name from kite.spec.PRESETS; default "default"
    k_bend = 500.0            # any KiteSpec field (kite.spec.SPEC_FIELDS)

    [[planes]]                # default: none; at most 6 (kite.planes.MAX_PLANES)
    point = [0.0, 0.0, 0.0]   # required: a point of the plane, m, 3 finite numbers
    normal = [0.0, 0.0, 1.0]  # required: towards the open side, any length but zero (it is normalised)
    friction = 0.5            # Coulomb's coefficient, 0 <= friction <= 10; default 0.5

    [water]                   # default: none (kite/water.py)
    level = 0.0               # m, the still surface's height; default 0
    density = 1000.0          # kg/m^3, 1 .. 20000; default 1000 (the sea: 1025)
    current = [0.2, 0.0]      # m/s, [x, y] or [x, y, z], each |c| <= 10; default none
    drag = 200.0              # 1/s, a wet point's drag rate relative to the water, 0 .. 1000; default 200
    layer = 0.0001            # m, the depth a point goes from dry to wet over, 1e-6 .. 1; default: material_thickness
    [[water.waves]]           # at most 4 Gerstner waves
    amplitude = 0.05          # required, m, > 0, with 2 pi amplitude / wavelength <= 0.5
    wavelength = 3.0          # required, m, 0.1 .. 1000
    direction = [1.0, 0.0]    # required, the way the crests travel, [x, y], not both zero
    phase = 0.0               # rad at t = 0; default 0

    [collisions]              # default: none, kites pass through each other (kite/collide.py)
    mode = "off"              # between workers: "off", "async" or "sync"; default "off"
    within = true             # kites of one worker touch each other and themselves; default true

    [[kites]]                 # one table per kite: at least 1, at most 10000
    name = "chicago-1"        # required, unique, [A-Za-z0-9_-]{1,64} (it becomes part of a network key)
    site = "Chicago"          # free text; default ""
    head = [0.0, 0.0, 2.5]    # required: the head centre, m, 3 finite numbers
    heading_deg = 0.0         # the direction the tail points in the xy plane, degrees from +x; default 0
    imagery = "matisse-bands" # any KiteSpec field, and preset, may be set per kite too

A kite's spec is its preset (its own ``preset``, else ``[kite]``'s, else "default"), then the
fields of ``[kite]``, then its own fields. ``[kite]`` must be a valid spec on its own. ``pinned``
is one of kite.spec.PIN_LAYOUTS or a list of ``[row, col]`` pairs; ``point_mass``, ``drag`` and
``skin_friction`` are left out for their defaults (TOML has no null). ``air`` is one of
kite.spec.AIR_MODELS: "relative" (the default: every air force acts on the velocity relative to
the air) or "paper" (the 2002 paper's model, the ``paper`` preset's).

Water (kite/water.py) is the room's too: a point below its surface floats or sinks by its kite's
``material_density`` and is carried by the current and the waves.

Planes (kite/planes.py) are the room's: every kite rests on them and slides along them, and each
kite must be released (flat, at rest, from its head along its heading) on the open side of every
plane.

Every error is a SceneError whose one-line message is ``<file>: <key>: <reason>``: the key is a
dotted path (``wind.velocity``, ``kites[2].k_bend``; kites count from 0) and the reason says what
is allowed and what was given. An error about the file as a whole (missing, unreadable, not
TOML) has the key ``-`` and reads ``<file>: <reason>``. Unknown keys are errors. A scene is
either loaded whole or not at all.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from kite.collide import COLLISION_MODES, Collisions
from kite.flock import Flock, heading_rotation
from kite.integrators import INTEGRATORS
from kite.keys import NAME_PATTERN
from kite.planes import DEFAULT_FRICTION, FRICTION_MAX, MAX_PLANES, Plane
from kite.spec import PIN_LAYOUTS, SPEC_FIELDS, WIND_MAX, KiteSpec, SpecError, preset
from kite.topology import build_topology
from kite.water import MAX_WAVES, Water, water, wave

DT_MIN, DT_MAX = 1e-6, 0.05  # s
FPS_MIN, FPS_MAX = 1, 240  # frames/s
MAX_KITES = 10_000
DTYPES = ("float32", "float64")
WHOLE_FILE = "-"  # the key of an error about the file as a whole, which its message leaves out

TOP_KEYS = ("scene", "wind", "kite", "planes", "water", "collisions", "kites")
COLLISION_KEYS = ("mode", "within")
TURN_MIN, TURN_MAX = 1.0, 3600.0  # s a turn of the wind, either way
WATER_KEYS = ("level", "density", "current", "drag", "layer", "waves")
WAVE_KEYS = ("amplitude", "wavelength", "direction", "phase")
PLANE_KEYS = ("point", "normal", "friction")
SCENE_KEYS = ("name", "integrator", "dt", "dtype", "fps")
WIND_KEYS = ("velocity", "direction", "speed", "turn_period")
OVERRIDE_KEYS = ("preset", *SPEC_FIELDS)
KITE_KEYS = ("name", "site", "head", "heading_deg", *OVERRIDE_KEYS)

_FIELD_TYPES = {f.name: f.type for f in dataclasses.fields(KiteSpec)}
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


class SceneError(ValueError):
    """A scene file is unreadable or invalid: ``path`` names the file, ``key`` the value, ``reason`` what is allowed."""

    def __init__(self, path: str, key: str, reason: str):
        super().__init__(f"{path}: {reason}" if key == WHOLE_FILE else f"{path}: {key}: {reason}")
        self.path = str(path)
        self.key = key
        self.reason = reason

    def __reduce__(self):
        return (type(self), (self.path, self.key, self.reason))


@dataclass(frozen=True)
class SceneKite:
    name: str
    spec: KiteSpec
    head: tuple[float, float, float]  # head centre, m
    heading: float  # radians from +x in the xy plane: where the tail points
    site: str


@dataclass(frozen=True)
class Scene:
    name: str
    integrator: str  # one of kite.stability.INTEGRATORS
    dt: float | Literal["auto"]  # s
    dtype: Literal["float32", "float64"]
    wind: tuple[float, float, float]  # m/s
    fps: float  # display frames/s
    kites: tuple[SceneKite, ...]
    source: str  # the file it came from, or "<string>"
    planes: tuple[Plane, ...] = ()  # what the kites rest on (kite/planes.py)
    water: Water | None = None  # what they float in (kite/water.py)
    collisions: Collisions | None = None  # whether and how kites touch (kite/collide.py); None: they do not
    wind_turn_s: float | None = None  # s a turn of the wind about z (negative: clockwise); None: it does not turn


class _Invalid(Exception):
    """Raised inside the parser, which does not know the file name; parse_scene adds it."""

    def __init__(self, key: str, reason: str):
        super().__init__(key, reason)
        self.key = key
        self.reason = reason


# -- reading -------------------------------------------------------------------------------


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and parse one scene file; raises SceneError naming the file."""
    source = str(path)
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise SceneError(source, WHOLE_FILE, "no such file") from None
    except IsADirectoryError:
        raise SceneError(source, WHOLE_FILE, "is a directory, not a scene file") from None
    except OSError as e:
        raise SceneError(source, WHOLE_FILE, f"cannot be read: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(source, WHOLE_FILE, f"must be UTF-8 text, byte {e.start} is not") from None
    return parse_scene(text, source)


def parse_scene(text: str, source: str = "<string>") -> Scene:
    """Parse scene TOML; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        message = " ".join(str(e).split())  # tomllib's message carries "(at line L, column C)"
        raise SceneError(source, WHOLE_FILE, f"TOML syntax error: {message}") from None
    try:
        return _scene(data, source)
    except _Invalid as e:
        raise SceneError(source, e.key, e.reason) from None


def _scene(data: dict, source: str) -> Scene:
    _check_keys("", data, TOP_KEYS)
    settings = _table("scene", data.get("scene", {}), SCENE_KEYS)
    name = settings.get("name", _default_name(source))
    if not (isinstance(name, str) and NAME_PATTERN.fullmatch(name)):
        raise _Invalid("scene.name", f"must be 1 to 64 of A-Z a-z 0-9 _ -, {_got(name)}")
    integrator = settings.get("integrator", "verlet")
    if integrator not in INTEGRATORS:
        raise _Invalid("scene.integrator", f"must be one of {', '.join(INTEGRATORS)}, {_got(integrator)}")
    dt = settings.get("dt", "auto")
    if dt != "auto":
        dt = _number(
            "scene.dt", dt, DT_MIN, DT_MAX, f'must be "auto" or a number of seconds, {DT_MIN:g} <= dt <= {DT_MAX:g}'
        )
    dtype = settings.get("dtype", "float32")
    if dtype not in DTYPES:
        raise _Invalid("scene.dtype", f"must be one of {', '.join(DTYPES)}, {_got(dtype)}")
    fps = _number(
        "scene.fps",
        settings.get("fps", 60),
        FPS_MIN,
        FPS_MAX,
        f"must be a number of frames/s, {FPS_MIN} <= fps <= {FPS_MAX}",
    )
    wind = _wind(data.get("wind", {}))

    overrides = _table("kite", data.get("kite", {}), OVERRIDE_KEYS)
    base_preset = _preset_name("kite", overrides)
    base_fields = _spec_fields("kite", overrides)
    _spec("kite", base_preset, base_fields)
    planes = _planes(data.get("planes", []))
    kites = _kites(data.get("kites"), base_preset, base_fields)
    _released_clear_of(kites, planes)
    sea = _water(data["water"]) if "water" in data else None
    touch = _collisions(data["collisions"]) if "collisions" in data else None
    return Scene(
        name, integrator, dt, dtype, wind, fps, kites, source, planes, sea, touch, _wind_turn(data.get("wind", {}))
    )


def _collisions(value) -> Collisions:
    table = _table("collisions", value, COLLISION_KEYS)
    mode = table.get("mode", "off")
    if mode not in COLLISION_MODES:
        raise _Invalid("collisions.mode", f"must be one of {', '.join(COLLISION_MODES)}, {_got(mode)}")
    within = table.get("within", True)
    if not isinstance(within, bool):
        raise _Invalid("collisions.within", f"must be true or false, {_got(within)}")
    return Collisions(mode, within)


def _wind_turn(table: dict) -> float | None:
    if "turn_period" not in table:
        return None
    allowed = f"must be a number of seconds a turn, {TURN_MIN:g} <= |turn_period| <= {TURN_MAX:g} (negative: clockwise)"
    period = _number("wind.turn_period", table["turn_period"], -TURN_MAX, TURN_MAX, allowed)
    if abs(period) < TURN_MIN:
        raise _Invalid("wind.turn_period", f"{allowed}, {_got(table['turn_period'])}")
    return period


def _default_name(source: str) -> str:
    return Path(source).stem if source.endswith(".toml") else "scene"


def _wind(value) -> tuple[float, float, float]:
    table = _table("wind", value, WIND_KEYS)
    if "velocity" in table and ("direction" in table or "speed" in table):
        raise _Invalid("wind", "give either velocity or direction and speed, not both")
    if "velocity" in table:
        allowed = f"must be 3 finite numbers [vx, vy, vz] in m/s, each between -{WIND_MAX:g} and {WIND_MAX:g}"
        velocity = _vector("wind.velocity", table["velocity"], allowed)
        if any(abs(c) > WIND_MAX for c in velocity):
            raise _Invalid("wind.velocity", f"{allowed}, {_got(table['velocity'])}")
        return velocity
    if "direction" in table or "speed" in table:
        for given, needed in (("direction", "speed"), ("speed", "direction")):
            if needed not in table:
                raise _Invalid(f"wind.{needed}", f"is required with wind.{given}")
        allowed = "must be 3 finite numbers [x, y, z], not all zero"
        direction = _vector("wind.direction", table["direction"], allowed)
        scale = max(abs(c) for c in direction)
        if scale == 0:
            raise _Invalid("wind.direction", f"{allowed}, {_got(table['direction'])}")
        unit = [c / scale for c in direction]  # divide first so huge components do not overflow the norm
        norm = math.hypot(*unit)
        speed = _number(
            "wind.speed", table["speed"], 0, WIND_MAX, f"must be a number of m/s, 0 <= speed <= {WIND_MAX:g}"
        )
        x, y, z = (c / norm * speed for c in unit)
        return (x, y, z)
    return (0.0, 0.0, 0.0)


def _array_of_tables(key: str, value, limit: int, what: str, allowed: tuple[str, ...], required: tuple[str, ...]):
    """``[[key]]``'s tables, each with its own key (``key[i]``), checked: at most ``limit`` of them, no
    unknown key, every ``required`` one there."""
    if not (isinstance(value, list) and all(isinstance(t, dict) for t in value)):
        raise _Invalid(key, f"must be an array of tables ([[{key}]]), {_got(value)}")
    if len(value) > limit:
        raise _Invalid(key, f"must list at most {limit} {what}, got {len(value)}")
    tables = []
    for i, table in enumerate(value):
        item = f"{key}[{i}]"
        _check_keys(item, table, allowed)
        for name in required:
            if name not in table:
                raise _Invalid(f"{item}.{name}", "is required")
        tables.append((item, table))
    return tables


def _planes(value) -> tuple[Plane, ...]:
    planes = []
    for key, table in _array_of_tables("planes", value, MAX_PLANES, "planes", PLANE_KEYS, ("point", "normal")):
        point = _vector(f"{key}.point", table["point"], "must be 3 finite numbers [x, y, z] in m")
        allowed = "must be 3 finite numbers [x, y, z] towards the open side, not all zero"
        normal = _vector(f"{key}.normal", table["normal"], allowed)
        if max(abs(c) for c in normal) == 0:
            raise _Invalid(f"{key}.normal", f"{allowed}, {_got(table['normal'])}")
        friction = _number(
            f"{key}.friction", table.get("friction", DEFAULT_FRICTION), 0, FRICTION_MAX,
            f"must be a Coulomb coefficient, 0 <= friction <= {FRICTION_MAX:g}",
        )  # fmt: skip
        planes.append(Plane.through(point, normal, friction))
    return tuple(planes)


def _checked_by(key: str, make, *args, **kwargs):
    """``make(*args, **kwargs)``, kite.water's checked constructors: their ValueError ("field: reason")
    as the scene's error at ``key.field``."""
    try:
        return make(*args, **kwargs)
    except ValueError as e:
        field, _, reason = str(e).partition(": ")
        raise _Invalid(f"{key}.{field}", reason) from None


def _water(value) -> Water:
    table = _table("water", value, WATER_KEYS)
    required = ("amplitude", "wavelength", "direction")
    waves = tuple(
        _checked_by(key, wave, t["amplitude"], t["wavelength"], t["direction"], t.get("phase", 0.0))
        for key, t in _array_of_tables("water.waves", table.get("waves", []), MAX_WAVES, "waves", WAVE_KEYS, required)
    )
    args = {name: table[name] for name in ("level", "density", "current", "drag", "layer") if name in table}
    return _checked_by("water", water, **args, waves=waves)


def _released_clear_of(kites: tuple[SceneKite, ...], planes: tuple[Plane, ...]) -> None:
    """Each kite's release pose (flat, from its head along its heading) on the open side of every
    plane: a kite released through a plane would be thrown out of it in one step."""
    if not planes:
        return
    for i, kite in enumerate(kites):
        rest = build_topology(kite.spec).rest_positions @ heading_rotation(kite.heading).T + kite.head
        for q, plane in enumerate(planes):
            depth = float(plane.depth(rest).max())
            if depth > 0:
                raise _Invalid(
                    f"kites[{i}].head",
                    f"the kite is released {depth:.3g} m through planes[{q}]: its head and its flat tail "
                    f"(from the head along heading_deg) must be on the side the plane's normal points to",
                )


def _kites(value, base_preset: str, base_fields: dict) -> tuple[SceneKite, ...]:
    if value is None or value == []:
        raise _Invalid("kites", "at least one [[kites]] table is required, got none")
    if not (isinstance(value, list) and all(isinstance(t, dict) for t in value)):
        raise _Invalid("kites", f"must be an array of tables ([[kites]]), {_got(value)}")
    if len(value) > MAX_KITES:
        raise _Invalid("kites", f"must list at most {MAX_KITES} kites, got {len(value)}")
    first_index: dict[str, int] = {}
    kites = []
    for i, table in enumerate(value):
        key = f"kites[{i}]"
        _check_keys(key, table, KITE_KEYS)
        if "name" not in table:
            raise _Invalid(f"{key}.name", "is required")
        name = table["name"]
        if not (isinstance(name, str) and NAME_PATTERN.fullmatch(name)):
            raise _Invalid(f"{key}.name", f"must be 1 to 64 of A-Z a-z 0-9 _ -, {_got(name)}")
        if name in first_index:
            raise _Invalid(f"{key}.name", f"must be unique, got {_show(name)} again (kites[{first_index[name]}].name)")
        first_index[name] = i
        site = table.get("site", "")
        if not isinstance(site, str):
            raise _Invalid(f"{key}.site", f"must be a string, {_got(site)}")
        if "head" not in table:
            raise _Invalid(f"{key}.head", "is required: the head centre [x, y, z] in m")
        head = _vector(f"{key}.head", table["head"], "must be 3 finite numbers [x, y, z] in m")
        heading_deg = _number(
            f"{key}.heading_deg", table.get("heading_deg", 0.0), None, None, "must be a finite number of degrees"
        )
        fields = {**base_fields, **_spec_fields(key, table)}
        spec = _spec(key, _preset_name(key, table) if "preset" in table else base_preset, fields)
        kites.append(SceneKite(name, spec, head, math.radians(heading_deg), site))
    return tuple(kites)


# -- kite specs ----------------------------------------------------------------------------


def _preset_name(key: str, table: dict) -> str:
    name = table.get("preset", "default")
    if not isinstance(name, str):
        raise _Invalid(f"{key}.preset", f"must be a preset name (a string), {_got(name)}")
    return name


def _spec_fields(key: str, table: dict) -> dict:
    """The KiteSpec fields set in ``table``, type-checked and converted (TOML lists to tuples)."""
    return {name: _spec_value(f"{key}.{name}", name, table[name]) for name in SPEC_FIELDS if name in table}


def _spec_value(key: str, name: str, value):
    kind = _FIELD_TYPES[name]
    if name == "pinned":
        if isinstance(value, str):
            return value  # KiteSpec checks the layout name
        if isinstance(value, list) and all(
            isinstance(p, list) and len(p) == 2 and all(_is_int(i) for i in p) for p in value
        ):
            return tuple((r, c) for r, c in value)
        raise _Invalid(key, f"must be one of {', '.join(PIN_LAYOUTS)} or a list of [row, col] pairs, {_got(value)}")
    if kind == "int" and not _is_int(value):
        raise _Invalid(key, f"must be an integer, {_got(value)}")
    if kind in ("float", "float | None"):
        return _number(key, value, None, None, "must be a finite number")
    if kind == "str" and not isinstance(value, str):
        raise _Invalid(key, f"must be a string, {_got(value)}")
    return value


def _spec(key: str, preset_name: str, fields: dict) -> KiteSpec:
    """KiteSpec's own checks, its SpecError renamed to the scene key that set the field."""
    try:
        return preset(preset_name).replace(**fields)
    except SpecError as e:
        raise _Invalid(f"{key}.{e.field}", e.reason) from None


# -- values --------------------------------------------------------------------------------


def _table(key: str, value, allowed: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise _Invalid(key, f"must be a table ([{key}]), {_got(value)}")
    _check_keys(key, value, allowed)
    return value


def _check_keys(key: str, table: dict, allowed: tuple[str, ...]) -> None:
    for name in table:
        if name not in allowed:
            close = difflib.get_close_matches(name, allowed, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise _Invalid(_join(key, name), f"unknown key{hint}; allowed: {', '.join(allowed)}")


def _join(key: str, name: str) -> str:
    name = name if _BARE_KEY.fullmatch(name) else json.dumps(name)
    return f"{key}.{name}" if key else name


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _number(key: str, value, lo: float | None, hi: float | None, allowed: str) -> float:
    """A finite number (bool is not one) within [lo, hi]; ``allowed`` starts the error's reason."""
    if not (_is_number(value) and (lo is None or value >= lo) and (hi is None or value <= hi)):
        raise _Invalid(key, f"{allowed}, {_got(value)}")
    return float(value)


def _vector(key: str, value, allowed: str) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3 and all(_is_number(c) for c in value)):
        raise _Invalid(key, f"{allowed}, {_got(value)}")
    x, y, z = (float(c) for c in value)
    return (x, y, z)


def _got(value) -> str:
    return f"got {_show(value)}"


def _show(value, limit: int = 80) -> str:
    """``value`` written as TOML would write it, on one line, cut to ``limit`` characters."""
    text = _toml(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_join('', k)} = {_toml(v)}" for k, v in value.items()) + "}"
    return value.isoformat() if hasattr(value, "isoformat") else repr(value)


# -- flocks --------------------------------------------------------------------------------


def scene_flocks(scene: Scene, dtype=None) -> list[tuple[Flock, list[str]]]:
    """One Flock per group of kites whose specs differ at most in imagery, with its kites' names in order.

    Imagery is only what a kite shows, not how it moves, so such kites share one batched state.
    A flock's ``spec`` is its first kite's; each kite's own imagery is in ``scene.kites``.
    ``dtype`` overrides the scene's.
    """
    groups: dict[KiteSpec, list[SceneKite]] = {}
    for kite in scene.kites:
        groups.setdefault(kite.spec.replace(imagery=KiteSpec.imagery), []).append(kite)  # the class default
    return [
        (
            Flock(
                kites[0].spec,
                heads=[k.head for k in kites],
                headings=[k.heading for k in kites],
                integrator=scene.integrator,
                dt=scene.dt,
                dtype=scene.dtype if dtype is None else dtype,
                wind=scene.wind,
                planes=scene.planes,
                water=scene.water,
            ),
            [k.name for k in kites],
        )
        for kites in groups.values()
    ]


__all__ = ["Scene", "SceneError", "SceneKite", "load_scene", "parse_scene", "scene_flocks"]
