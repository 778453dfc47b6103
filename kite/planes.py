"""Planes the kites rest on and slide along: a floor, walls. A scene declares them; every flock of
the scene steps with them.

A plane is the set n . x = offset with unit normal n; the side it points to is open, the other
solid. After each step (kite/integrators.py's ``project_planes``, kite/native/forces.h's
``project``) each free point below a plane by depth s is put back onto it (x += s n) and its
velocity u loses what points into the plane: the normal impulse j = max(0, -n . u), so nothing
bounces; the tangential velocity u_t = u - (n . u) n is then cut by mu j, and to zero when that
is more (Coulomb friction: sliding decelerates by mu times the normal acceleration, a slow point
sticks). A projection after the step adds no stiffness to the kite, so the stable step that
``dt = "auto"`` picks is unchanged, where a penalty spring would have lowered it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_PLANES = 6  # a floor, a ceiling and four walls: the C tier's params hold this many
DEFAULT_FRICTION = 0.5  # Coulomb's mu for paper on a floor (0.3 to 0.6 measured for paper on wood)
FRICTION_MAX = 10.0


@dataclass(frozen=True)
class Plane:
    normal: tuple[float, float, float]  # unit, pointing to the open side
    offset: float  # m: the plane is n . x = offset
    friction: float = DEFAULT_FRICTION  # Coulomb's mu, 0 .. FRICTION_MAX

    @staticmethod
    def through(point, normal, friction: float = DEFAULT_FRICTION) -> Plane:
        """The plane through ``point`` with ``normal`` (any length but zero; it is normalised)."""
        scale = max(abs(c) for c in normal)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"normal: must be 3 finite numbers, not all zero, got {list(normal)}")
        unit = [c / scale for c in normal]
        norm = math.hypot(*unit)
        n = tuple(c / norm for c in unit)
        if not (math.isfinite(friction) and 0 <= friction <= FRICTION_MAX):
            raise ValueError(f"friction: must be a number 0 <= friction <= {FRICTION_MAX:g}, got {friction!r}")
        return Plane(n, float(sum(a * b for a, b in zip(n, point, strict=True))), float(friction))

    def depth(self, x):
        """How far (m) the (..., 3) points ``x`` are below the plane: positive inside, negative above."""
        return self.offset - (x[..., 0] * self.normal[0] + x[..., 1] * self.normal[1] + x[..., 2] * self.normal[2])


def floor(z: float = 0.0, friction: float = DEFAULT_FRICTION) -> Plane:
    """The horizontal floor at height ``z``."""
    return Plane.through((0.0, 0.0, z), (0.0, 0.0, 1.0), friction)


__all__ = ["DEFAULT_FRICTION", "MAX_PLANES", "Plane", "floor"]
