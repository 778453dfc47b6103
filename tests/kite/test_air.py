"""The air: in the relative air (the default) every air force acts on the velocity relative to the
air; in the paper's, the drag acts on the absolute velocity and there is no skin friction. The
forces against their closed forms, their Jacobian against their derivative, and what a hanging
tail does with them. All in float64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kite.flock import Flock
from kite.forces import jacobians
from kite.integrators import implicit_operator
from kite.spec import PRESETS, KiteSpec, flat_plate_skin_friction

F64 = np.float64
STILL_AIR_FORCES = dict(gravity=0.0, wind_coefficient=0.0, skin_friction=0.0)


pytestmark = pytest.mark.usefixtures("one_numba_thread")  # tests/kite/conftest.py


def forces(spec: KiteSpec, wind, velocity=(0.0, 0.0, 0.0), heading: float = 0.0) -> np.ndarray:
    """(N, 3) the forces on a flat kite at rest shape, moving at ``velocity``, in ``wind``."""
    flock = Flock(spec, heads=[(0, 0, 0)], headings=[heading], integrator="verlet", dtype=F64, wind=wind)
    flock.v[0] = velocity
    return flock.forces()[0]


def test_the_default_air_is_relative_and_the_paper_preset_keeps_the_papers():
    assert KiteSpec().air == "relative" and PRESETS["paper"].air == "paper"
    assert PRESETS["paper"].mu_skin == 0.0


def test_the_relative_drag_pushes_a_still_kite_by_mu_d_times_the_wind_and_the_papers_does_not():
    wind = np.array([1.5, -0.5, 0.25])
    relative = forces(KiteSpec(**STILL_AIR_FORCES), wind)
    paper = forces(KiteSpec(air="paper", **STILL_AIR_FORCES), wind)
    spec = KiteSpec()
    np.testing.assert_allclose(relative, np.broadcast_to(spec.mu_drag * wind, relative.shape), atol=1e-12)
    np.testing.assert_allclose(paper, 0.0, atol=1e-12)


def test_a_kite_carried_at_the_winds_velocity_feels_no_air_at_all():
    """In the relative air every air force vanishes when the kite moves with the air; in the
    paper's the drag still holds it back by mu_d w a point."""
    wind = (2.0, 1.0, -0.5)
    spec = KiteSpec(gravity=0.0, skin_friction=0.3)
    np.testing.assert_allclose(forces(spec, wind, velocity=wind), 0.0, atol=1e-12)
    paper = forces(spec.replace(air="paper"), wind, velocity=wind)
    np.testing.assert_allclose(paper, np.broadcast_to(-spec.mu_drag * np.array(wind), paper.shape), atol=1e-12)


def test_skin_friction_is_mu_t_area_times_the_wind_along_the_surface():
    # A flat kite (normal +z) in a wind with a normal part: the skin friction takes only the
    # tangential part, mu_t (W L) w_t in all, whatever the mesh; the normal part is the pressure's.
    mu_t = 0.4
    spec = KiteSpec(rows=3, cols=8, gravity=0.0, wind_coefficient=0.0, drag=0.0, skin_friction=mu_t)
    wind = np.array([3.0, -2.0, 1.5])
    area = spec.width_m * spec.length_m
    np.testing.assert_allclose(forces(spec, wind).sum(axis=0), [mu_t * area * 3.0, -mu_t * area * 2.0, 0.0], atol=1e-12)
    # and through a moving kite the same: it acts on w - v
    moving = forces(spec, (0.0, 0.0, 0.0), velocity=-wind).sum(axis=0)
    np.testing.assert_allclose(moving, [mu_t * area * 3.0, -mu_t * area * 2.0, 0.0], atol=1e-12)


def test_the_skin_friction_default_is_the_flat_plate_estimate_at_3_m_per_s():
    spec = KiteSpec()
    assert spec.mu_skin == flat_plate_skin_friction(spec.length_m)
    re = 3.0 * spec.length_m / 1.5e-5  # 1.8e6: past the laminar boundary layer's end
    c_f = 0.074 * re**-0.2 - 1742 / re
    assert spec.mu_skin == pytest.approx(1.2 * c_f * 3.0, rel=1e-12)
    assert 0.005 < spec.mu_skin < 0.02  # N s/m^3: a two-hundredth of the pressure's mu_w = 2
    # a short plate stays laminar: Blasius
    assert flat_plate_skin_friction(1.0, 3.0) == pytest.approx(1.2 * 1.328 / math.sqrt(2e5) * 3.0)


@pytest.mark.parametrize("air", ["relative", "paper"])
def test_the_air_forces_jacobian_is_their_derivative_by_velocity(air):
    """implicit_euler's matrix A = M - h dF/dv - h^2 dF/dx, applied to a velocity change q, against
    the forces' own finite difference: (A q - M q) / h -> -dF/dv q as h -> 0 (soft springs keep
    their h^2 term negligible). The kite is bent and moving, the wind oblique, the skin friction
    large, so that every term of the pressure and the skin friction counts."""
    soft = dict(k_structural=1.0, k_shear=1.0, k_bend=1.0)
    spec = KiteSpec(rows=3, cols=6, skin_friction=1.5, air=air, **soft)
    flock = Flock(spec, heads=[(0, 0, 0)], integrator="implicit_euler", dtype=F64, wind=(2.0, -1.0, 3.0))
    rng = np.random.default_rng(3)
    flock.x[0] += 0.05 * rng.standard_normal(flock.x[0].shape)
    flock.v[0] = rng.standard_normal(flock.v[0].shape)
    x, v = flock._x[0], flock._v[0]
    g, p = flock._g, flock.params(flock.dt)
    n, ns, nt = x.shape[1], len(g.si), len(g.tris)
    h = 1e-10  # s: the springs' h^2 k q is then 1e-9 of the air's h mu q
    jac = np.zeros((3, 6, max(n, ns, nt)))
    j_point, j_spring, u, j_tri = jac[0, 0, :n], jac[0, 1:3, :ns], jac[1, :3, :ns], jac[2, :, :nt]
    jacobians(x, v, h, g, p, j_point, j_spring, u, j_tri, np.zeros((3, n)), 0.0)
    q = rng.standard_normal((3, n))
    aq = np.zeros((3, n))
    implicit_operator(q, aq, g, j_point, j_spring, u, j_tri)
    eps = 1e-3  # the air forces are linear in v: the difference is exact but for rounding
    f0 = flock.forces()[0].T.copy()
    flock._v[0] += eps * q
    df = (flock.forces()[0].T - f0) / eps
    free = flock.topology.inv_mass > 0
    expected = -df[:, free]
    got = (aq - g.mass * q)[:, free] / h
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * np.abs(expected).max())


def tip_offset(air: str, heading_deg: float, speed: float, seconds: float, **spec) -> float:
    """Downwind (x) offset of the tail tip from the head, m, after ``seconds`` in a wind ``speed``
    along +x, the kite released flat at rest (the fast tier does not run one kite: reference tier)."""
    head = (0.0, 0.0, 12.0)
    flock = Flock(
        KiteSpec(air=air, **spec), heads=[head], headings=[math.radians(heading_deg)], dtype=F64, wind=(speed, 0, 0)
    )
    flock.step(int(round(seconds / flock.dt)))
    assert flock.counts.events[0] == 0
    return float(flock.x[0, flock.topology.cols - 1 :: flock.topology.cols, 0].mean() - head[0])


def test_the_relative_air_carries_a_tail_the_wind_meets_edge_on():
    """Heading 90 degrees: the tail hangs in the xz plane... released along +y, it falls to hang
    with its face along the wind. The paper's air barely moves it (only the normal pressure acts,
    and the still air's drag holds it back); the relative air's drag carries it downwind."""
    relative = tip_offset("relative", 90.0, 4.0, 6.0)
    paper = tip_offset("paper", 90.0, 4.0, 6.0)
    assert relative > 5.0  # m, of a 9.14 m tail
    assert relative > 3 * paper
