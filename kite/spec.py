"""The kite's physical description: one frozen dataclass, the home of every physical default.

Units are SI throughout: metres, kilograms, seconds, newtons. The grid has ``rows`` points
across the kite's width and ``cols`` points along its length; point ``(r, c)`` has index
``r * cols + c``, and column 0 is the head, where the kite is anchored.

Interpretation of the 2002 paper's constants (Venkataraman, Leigh, Coffin):

- The paper gives k = 1000 N/m and a viscous drag "20.0 N/m" but no mass. Read literally, a
  drag of 20 N s/m on a point of about a gram is a damping rate of 20,000 1/s: the tail
  would hang like syrup and no explicit integrator could step it. We read the 20 as a
  damping *rate* of 20 1/s (mu_d = 20 s^-1 times the point mass), which gives a tail that
  settles in a fraction of a second, as the paper describes, and we weigh the tail like
  Jackie Matisse's crepe and Teflon kites: 45 g/m2, so 1.0 g per point for the default
  5 x 50 kite of 0.61 m x 9.14 m.
- The paper's spring force k (L - L0)(P_ij - P_kl) is not normalised: it scales with the
  spring's length a second time. We use Hooke's law along the unit spring direction,
  k (L - L0) u, and say so; the ``paper`` preset keeps the paper's numbers, not its typo.
- The paper's wind acts per point, mu_w (n . (v_w - v)) n, with no area. We apply it per
  triangle, scaled by the triangle's area, so a kite's wind load does not depend on how
  finely it is meshed; mu_w is then a pressure coefficient in N s/m^3. A flat plate in air
  has a quadratic drag 0.5 rho C_d |v|^2 ~ 0.7 |v|^2 N/m2, which a linear law matches near
  3 m/s with mu_w ~ 2.

The air (``air``): the paper's forces are the wind's pressure on each triangle, which depends
on the velocity relative to the air, and a viscous drag -mu_d v on the absolute velocity, so
that still air holds a tail back even when the air itself moves. ``air = "relative"`` (the
default) makes every air force act on the velocity relative to the air, v - w:

- the viscous drag is -mu_d (v - w): a tail in moving air is carried along by it;
- the pressure is the paper's, mu_w A (n_hat . (w - v)) n_hat, on each triangle;
- the skin friction is the air's drag along the surface: mu_t A times the tangential part of
  (w - v), (I - n_hat n_hat^T)(w - v), on each triangle, a third to each corner.

``air = "paper"`` keeps the paper's model (absolute drag, no skin friction); the ``paper``
preset flies it.

The skin friction's default, mu_t (``skin_friction`` None: ``flat_plate_skin_friction``),
comes from a flat plate in a stream along it, linearised as the pressure is: both faces of a
plate of length L in air at speed U carry a stress 2 x 0.5 rho C_f U^2, with C_f of a boundary
layer laminar from the leading edge and turbulent past Re = 5e5 (Prandtl and Schlichting's
mixed formula C_f = 0.074 Re^-1/5 - 1742 / Re, Re = U L / nu; Blasius' laminar 1.328 Re^-1/2
below 5e5). The linear law mu_t U that matches it at the pressure's U0 = 3 m/s is
mu_t = rho C_f(U0) U0: for the 9.14 m tail Re = 1.8e6, C_f = 0.0032, mu_t = 0.011 N s/m^3,
about a two-hundredth of mu_w. Air's skin friction on a flat tail is small; the viscous drag
(mu_d / area = 20 1/s x 45 g/m2 = 0.9 N s/m^3, the paper's damping read as a rate) is 80 times
larger, and it, not the skin friction, is what carries a tail that the wind meets edge-on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

# Names of the spring kinds, in the order of ``Topology.spring_kind`` codes.
SPRING_KINDS = ("structural", "shear", "bend")

# Anchor layouts a scene can name instead of listing points.
PIN_LAYOUTS = ("head_corners", "head_edge", "none")
# The air models a spec may fly in (see the module docstring).
AIR_MODELS = ("relative", "paper")
# Air at 20 C, and the speed the air forces' linear laws are matched at (the pressure's).
AIR_DENSITY = 1.2  # kg/m^3
AIR_KINEMATIC_VISCOSITY = 1.5e-5  # m^2/s
AIR_TYPICAL_SPEED = 3.0  # m/s
# The strongest wind anything accepts (scene files, the wire), m/s per component and in speed.
WIND_MAX = 100.0
PINS_ALLOWED = f"must be one of {', '.join(PIN_LAYOUTS)} or a list of [row, col]"


class SpecError(ValueError):
    """A kite spec field is out of range; ``field`` names it, the message says what is allowed."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.reason = message


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise SpecError(name, f"must be a finite number > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise SpecError(name, f"must be a finite number >= 0, got {value!r}")


def flat_plate_skin_friction(length_m: float, speed: float = AIR_TYPICAL_SPEED) -> float:
    """mu_t, N s/m^3: the linear skin friction matching a flat plate of ``length_m`` in a stream
    along it at ``speed`` (both faces; see the module docstring)."""
    re = speed * length_m / AIR_KINEMATIC_VISCOSITY
    c_f = 1.328 / math.sqrt(re) if re < 5e5 else 0.074 * re**-0.2 - 1742.0 / re
    return AIR_DENSITY * c_f * speed


@dataclass(frozen=True)
class KiteSpec:
    """One kite tail: its grid, size, mass, springs, air coefficients and anchors."""

    rows: int = 5  # points across the width
    cols: int = 50  # points along the length; column 0 is the head
    width_m: float = 0.61  # 2 ft
    length_m: float = 9.14  # 30 ft
    areal_density: float = 0.045  # kg/m^2 (crepe / Teflon tails: 30-50 g/m^2)
    point_mass: float | None = None  # kg per point; overrides areal_density when set
    k_structural: float = 1000.0  # N/m
    k_shear: float = 1000.0  # N/m
    k_bend: float = 1000.0  # N/m
    spring_damping: float = 0.0  # N s/m, along each spring
    drag: float | None = None  # mu_d, N s/m per point; None: 20 1/s times the point mass
    wind_coefficient: float = 2.0  # mu_w, N s/m^3 (force per area per m/s of normal wind)
    air: str = "relative"  # one of AIR_MODELS: what the air forces act on (see the module docstring)
    skin_friction: float | None = None  # mu_t, N s/m^3 along the surface; None: the flat-plate estimate
    gravity: float = 9.81  # m/s^2, acting along -z
    material_density: float = 500.0  # kg/m^3, the tail's material in water: crepe ~500 floats, Teflon 2200 sinks
    thickness: float = 0.01  # m: how close another sheet (or its own, away from a point) comes (kite/collide.py)
    pinned: str | tuple[tuple[int, int], ...] = "head_corners"
    imagery: str = "matisse-bands"
    blowup_stretch: float = 10.0  # a spring longer than this many rest lengths is a blow-up
    blowup_speed: float = 300.0  # m/s: a point faster than this is a blow-up (the wind tops out at 100)

    def __post_init__(self) -> None:
        for name in ("rows", "cols"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise SpecError(name, f"must be an integer, got {value!r}")
        if self.rows < 2:
            raise SpecError("rows", f"must be >= 2 (a kite needs a width), got {self.rows}")
        if self.cols < 3:
            raise SpecError("cols", f"must be >= 3 (bend springs span 3 points), got {self.cols}")
        if self.rows * self.cols > 100_000:
            raise SpecError("rows", f"rows * cols must be <= 100000, got {self.rows * self.cols}")
        for name in ("width_m", "length_m", "areal_density", "k_structural", "k_shear", "k_bend", "material_density"):
            _positive(name, getattr(self, name))
        _positive("thickness", self.thickness)
        if self.thickness > 1.0:
            raise SpecError("thickness", f"must be at most 1 m, got {self.thickness!r}")
        for name in ("spring_damping", "wind_coefficient", "gravity"):
            _non_negative(name, getattr(self, name))
        if self.point_mass is not None:
            _positive("point_mass", self.point_mass)
        if self.drag is not None:
            _non_negative("drag", self.drag)
        if self.skin_friction is not None:
            _non_negative("skin_friction", self.skin_friction)
        if self.air not in AIR_MODELS:
            raise SpecError("air", f"must be one of {', '.join(AIR_MODELS)}, got {self.air!r}")
        _positive("blowup_speed", self.blowup_speed)
        if not (isinstance(self.blowup_stretch, (int, float)) and self.blowup_stretch > 1):
            raise SpecError("blowup_stretch", f"must be a number > 1, got {self.blowup_stretch!r}")
        if not isinstance(self.imagery, str) or not self.imagery:
            raise SpecError("imagery", f"must be a non-empty string, got {self.imagery!r}")
        if not isinstance(self.pinned, str):  # lists (from TOML) become tuples: the spec stays hashable
            object.__setattr__(self, "pinned", tuple(tuple(p) if isinstance(p, list) else p for p in self.pinned))
        self._resolve_pins(self.pinned)  # validates

    @property
    def pinned_points(self) -> tuple[tuple[int, int], ...]:
        """The pinned (row, col) points; a layout name is kept as given, so ``replace(rows=...)`` follows it."""
        return self._resolve_pins(self.pinned)

    def _resolve_pins(self, pinned) -> tuple[tuple[int, int], ...]:
        if isinstance(pinned, str):
            if pinned == "head_corners":
                return ((0, 0), (self.rows - 1, 0))
            if pinned == "head_edge":
                return tuple((r, 0) for r in range(self.rows))
            if pinned == "none":
                return ()
            raise SpecError(
                "pinned", f"must be one of {', '.join(PIN_LAYOUTS)} or a list of [row, col], got {pinned!r}"
            )
        try:
            pins = tuple((int(r), int(c)) for r, c in pinned)
        except (TypeError, ValueError):
            raise SpecError(
                "pinned", f"must be one of {', '.join(PIN_LAYOUTS)} or a list of [row, col], got {pinned!r}"
            ) from None
        for r, c in pins:
            if not (0 <= r < self.rows and 0 <= c < self.cols):
                raise SpecError("pinned", f"point [{r}, {c}] is outside the {self.rows} x {self.cols} grid")
        if len(set(pins)) != len(pins):
            raise SpecError("pinned", "lists a point twice")
        return pins

    @property
    def n_points(self) -> int:
        return self.rows * self.cols

    @property
    def mass_per_point(self) -> float:
        """kg; uniform over the points, as in the paper."""
        if self.point_mass is not None:
            return float(self.point_mass)
        return self.areal_density * self.width_m * self.length_m / self.n_points

    @property
    def mu_drag(self) -> float:
        """Viscous drag per point, N s/m."""
        return 20.0 * self.mass_per_point if self.drag is None else float(self.drag)

    @property
    def relative_air(self) -> bool:
        """Whether the drag acts on the velocity relative to the air (and the skin friction acts)."""
        return self.air == "relative"

    @property
    def mu_skin(self) -> float:
        """Skin friction, N s/m^3: 0 in the paper's air."""
        if not self.relative_air:
            return 0.0
        return flat_plate_skin_friction(self.length_m) if self.skin_friction is None else float(self.skin_friction)

    @property
    def material_thickness(self) -> float:
        """m: the tail's mass per area over its material's density (90 um of crepe by default); not
        ``thickness``, the distance contacts keep (a sheet flutters: 1 cm by default)."""
        return self.mass_per_point * self.n_points / (self.width_m * self.length_m) / self.material_density

    @property
    def total_mass(self) -> float:
        return self.mass_per_point * self.n_points

    def replace(self, **changes) -> KiteSpec:
        return dataclasses.replace(self, **changes)


# The paper's text taken literally: k = 1000 N/m for every spring, mu_d = 20 N s/m per point,
# g = 9.8 m/s^2, (no mass is given) 1 g per point, and the paper's air. Explicit integrators
# cannot step this drag at any useful dt (its rate is 20,000 1/s); implicit_euler can.
PRESETS: dict[str, KiteSpec] = {
    "default": KiteSpec(),
    "paper": KiteSpec(point_mass=0.001, drag=20.0, gravity=9.8, air="paper"),
}

SPEC_FIELDS = tuple(f.name for f in dataclasses.fields(KiteSpec))


def preset(name: str) -> KiteSpec:
    try:
        return PRESETS[name]
    except KeyError:
        raise SpecError("preset", f"must be one of {', '.join(PRESETS)}, got {name!r}") from None


__all__ = [
    "AIR_MODELS", "KiteSpec", "SpecError", "PRESETS", "SPEC_FIELDS", "SPRING_KINDS", "PIN_LAYOUTS",
    "flat_plate_skin_friction", "preset",
]  # fmt: skip
