"""Water: a scene's sea, with its level, density, current and waves, and what it does to a point.

A scene's ``[water]`` (kite/scene.py) becomes one ``Water``. Its surface is the still level plus a
sum of Gerstner waves (at most ``MAX_WAVES``), each of amplitude A, wavelength L and horizontal
direction d, with wavenumber k = 2 pi / L and deep water's dispersion, omega = sqrt(g k):

    phase    theta = k d . (x, y) + phase_0 - omega t
    height   eta(x, y, t) = level + sum A cos(theta)
    velocity u(x, y, s, t) = current + sum A omega decay(k s) (cos(theta) d, sin(theta))

The velocity is Gerstner's (a surface particle goes round a circle of radius A); the height is its
first order in the steepness A k, taken at the point's own horizontal position (a Gerstner
surface's exact height there differs by at most A^2 k / 2: 3 mm for the shipped scene's longest
wave), so that the physics, the viewer and the benchmark read one surface without solving for the
particle under a point. Below the surface the orbital motion fades with depth s as
decay(k s) = 1 / (1 + q + q^2/2 + q^3/6), q = k s: e^-q's first four terms inverted, within 2 % of
e^-q for q <= 1, positive, and cheap in the fast tier (an exponential per point and wave is not).

What the water does to a free point of mass m at depth s = eta - z (kite/forces.py's ``water``,
kite/native/forces.h's twin): nothing above the surface; below it, by its wet fraction
f = min(1, s / layer), where ``layer`` is by default the tail's material thickness (its areal density over
its material density: 90 um for 45 g/m^2 of crepe), so that the buoyancy is what a sheet of that
thickness displaces, and its stiffness the hydrostatic rho_water g A per point (219 N/m for the
default tail's 0.022 m^2: far below a spring's, so the stable step is unchanged),

    buoyancy    f m g rho_water / rho_material   (up; the tail's material density is a KiteSpec field)
    drag        f m drag (u - v)                   (a rate, 1/s, relative to the water)
    dry air     the air's viscous drag on the point given back as it sinks to where it floats:
                f_air mu_d (v - w), f_air = min(1, s / afloat), afloat the depth a floating point
                rests at (layer rho_material / rho_water, the layer for a material that sinks)

so crepe (500 kg/m^3 by default) floats with f = rho_material / rho_water of its thickness under
the surface and Teflon (2200 kg/m^3) sinks. (A thicker ``layer`` softens the surface: tried at
1 cm, the buoyancy's stiffness was a hundredth of the hydrostatic one, below the air's pressure
on a tail rising with a wave, and floating tails rode up to 12 cm off a 6 cm swell.)

The default drag rate, 200 1/s, is ten times the air's 20 1/s, and the air's drag is given back
to a point afloat: a floating tail drifts at the current's speed (without waves 0.2 m/s in a
0.2 m/s current; the air's skin friction holds it back by a few mm/s), and the step stays stable
for every integrator at its auto step (h drag < 2 wants h < 10 ms). The air's pressure and skin
friction act on every triangle, wet or dry: a floating tail's top face is in the air.

What the model leaves out: capillary adhesion (a wet sheet clings to the surface) and the air's
quadratic pressure. Under the linear pressure the default tail falls through still air at
0.15 m/s at most, so a surface that falls faster than that (A omega > 0.15 m/s) leaves a floating
tail's edges behind it, up to 12 cm off a 4 cm swell of 4 m; the shipped scene's waves fall at
under 0.13 m/s together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_WAVES = 4  # the C tier's params hold this many
# per wave in the params: k d_x, k d_y, A, omega, the phase at the call's start, k, A omega d_x, A omega d_y, A omega
WAVE_PARAMS = 9
DEFAULT_DENSITY = 1000.0  # kg/m^3, fresh water (the sea: 1025)
DEFAULT_DRAG = 200.0  # 1/s
CURRENT_MAX = 10.0  # m/s
STEEPNESS_MAX = 0.5  # A k: a Gerstner wave past about 1 loops over itself
GRAVITY = 9.81  # m/s^2: the waves' dispersion (deep water)


@dataclass(frozen=True)
class Wave:
    amplitude: float  # m
    wavelength: float  # m
    direction: tuple[float, float]  # horizontal unit vector the crests travel along
    phase: float = 0.0  # rad, at t = 0

    @property
    def k(self) -> float:
        return 2 * math.pi / self.wavelength

    @property
    def omega(self) -> float:
        return math.sqrt(GRAVITY * self.k)

    @property
    def speed(self) -> float:
        """The crests' speed, m/s."""
        return self.omega / self.k

    @property
    def period(self) -> float:
        return 2 * math.pi / self.omega


@dataclass(frozen=True)
class Water:
    level: float = 0.0  # m: the still surface's height
    density: float = DEFAULT_DENSITY  # kg/m^3
    current: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s
    drag: float = DEFAULT_DRAG  # 1/s: a wet point's drag rate relative to the water
    layer: float | None = None  # m: the depth a point goes from dry to wet over; None: KiteSpec.material_thickness
    waves: tuple[Wave, ...] = ()

    @property
    def crest(self) -> float:
        """The highest the surface reaches, m: a point above it is dry whatever the waves do."""
        return self.level + sum(w.amplitude for w in self.waves)

    def params(self, time: float) -> list[float]:
        """(WAVE_PARAMS * MAX_WAVES,) each wave's k d_x, k d_y, A, omega, its phase at ``time``
        (s, the wave clock, in float64 and reduced to [-pi, pi] so that float32 kernels keep its
        digits), k, and its orbital speed A omega along d_x, d_y and alone; zeros past the last."""
        out = [0.0] * (WAVE_PARAMS * MAX_WAVES)
        for q, w in enumerate(self.waves):
            phase = math.remainder(w.phase - w.omega * time, 2 * math.pi)
            k, dx, dy, speed = w.k, w.direction[0], w.direction[1], w.amplitude * w.omega
            out[WAVE_PARAMS * q : WAVE_PARAMS * (q + 1)] = [k * dx, k * dy, w.amplitude, w.omega, phase, k,
                                                             speed * dx, speed * dy, speed]  # fmt: skip
        return out

    # -- the surface, in numpy: the viewer, the benchmarks and the tests read the kernels' one -----

    def height(self, x, y, time: float) -> np.ndarray:
        """eta(x, y, t), m, for arrays x, y (any shape, broadcast) at ``time`` (the wave clock, s)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        eta = np.full(np.broadcast(x, y).shape, self.level)
        for w in self.waves:
            k = w.k
            eta += w.amplitude * np.cos(k * (w.direction[0] * x + w.direction[1] * y) + w.phase - w.omega * time)
        return eta


def wave(amplitude: float, wavelength: float, direction, phase: float = 0.0) -> Wave:
    """A checked ``Wave``; ValueError naming the field and what is allowed."""
    if not (_finite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude: must be a number of metres > 0, got {amplitude!r}")
    if not (_finite(wavelength) and 0.1 <= wavelength <= 1000):
        raise ValueError(f"wavelength: must be a number of metres, 0.1 <= wavelength <= 1000, got {wavelength!r}")
    d = list(direction) if isinstance(direction, (list, tuple)) else None
    if d is not None and len(d) == 3 and _finite(d[2]) and d[2] == 0:
        d = d[:2]
    if not (d is not None and len(d) == 2 and all(_finite(c) for c in d) and max(abs(c) for c in d) > 0):
        raise ValueError(f"direction: must be 2 finite numbers [x, y] (horizontal), not both zero, got {direction!r}")
    scale = max(abs(c) for c in d)
    ux, uy = d[0] / scale, d[1] / scale
    norm = math.hypot(ux, uy)
    if not _finite(phase):
        raise ValueError(f"phase: must be a finite number of radians, got {phase!r}")
    w = Wave(float(amplitude), float(wavelength), (ux / norm, uy / norm), float(phase))
    if w.amplitude * w.k > STEEPNESS_MAX:
        raise ValueError(
            f"amplitude: {amplitude:g} m on a {wavelength:g} m wave is too steep: 2 pi amplitude / wavelength must be "
            f"<= {STEEPNESS_MAX:g} (here {w.amplitude * w.k:.3g})"
        )
    return w


def water(
    level: float = 0.0,
    density: float = DEFAULT_DENSITY,
    current=(0.0, 0.0, 0.0),
    drag: float = DEFAULT_DRAG,
    layer: float | None = None,
    waves: tuple[Wave, ...] = (),
) -> Water:
    """A checked ``Water``; ValueError naming the field and what is allowed."""
    if not (_finite(level) and abs(level) <= 1000):
        raise ValueError(f"level: must be a number of metres, -1000 <= level <= 1000, got {level!r}")
    if not (_finite(density) and 1 <= density <= 20000):
        raise ValueError(f"density: must be a number of kg/m^3, 1 <= density <= 20000, got {density!r}")
    c = list(current) if isinstance(current, (list, tuple)) else None
    if c is not None and len(c) == 2:
        c = [*c, 0.0]
    if not (c is not None and len(c) == 3 and all(_finite(v) and abs(v) <= CURRENT_MAX for v in c)):
        raise ValueError(
            f"current: must be 2 or 3 finite numbers [x, y(, z)] in m/s, each between -{CURRENT_MAX:g} and "
            f"{CURRENT_MAX:g}, got {current!r}"
        )
    if not (_finite(drag) and 0 <= drag <= 1000):
        raise ValueError(f"drag: must be a rate in 1/s, 0 <= drag <= 1000, got {drag!r}")
    if layer is not None and not (_finite(layer) and 1e-6 <= layer <= 1):
        raise ValueError(f"layer: must be a number of metres, 1e-6 <= layer <= 1, got {layer!r}")
    if len(waves) > MAX_WAVES:
        raise ValueError(f"waves: at most {MAX_WAVES}, got {len(waves)}")
    layer = None if layer is None else float(layer)
    return Water(float(level), float(density), tuple(float(v) for v in c), float(drag), layer, tuple(waves))


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


__all__ = ["MAX_WAVES", "WAVE_PARAMS", "Water", "Wave", "water", "wave"]
