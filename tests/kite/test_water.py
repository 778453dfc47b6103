"""Water (kite/water.py): tails float or sink by their material, ride the waves, drift with the
current, and the fast tier steps the same water as the reference tier."""

from __future__ import annotations

import dataclasses

import numba
import numpy as np
import pytest

from kite import model, native
from kite.flock import Flock
from kite.planes import floor
from kite.scene import SceneError, parse_scene
from kite.spec import KiteSpec
from kite.water import water, wave

F64 = np.float64
SEA = water(current=(0.2, 0.0), waves=(wave(0.025, 5.0, [1.0, 0.3]), wave(0.01, 2.5, [0.5, -1.0])))
FREE = KiteSpec(pinned="none")


@pytest.fixture(autouse=True, scope="module")
def one_numba_thread():
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


def on_the_sea(n: int, dtype=F64, sea=SEA, spec=FREE, **kw) -> Flock:
    """``n`` free tails released flat on the still level, across the current, 2 m apart."""
    heads = [(-10.0 + 2.0 * (k % 8), -4.5 + 1.5 * (k // 8), sea.level) for k in range(n)]
    flock = Flock(spec, heads=heads, headings=[np.pi / 2] * n, dtype=dtype, water=sea, **kw)
    flock.wave_epoch = 1234.5  # any wave clock: the phases come from it
    return flock


def fly(flock: Flock, seconds: float, frame_s: float = 1 / 30) -> None:
    steps = max(1, round(frame_s / flock.dt))
    for _ in range(round(seconds / frame_s)):
        flock.step(steps)


def test_the_fast_tier_steps_the_water_as_the_reference_tier_does_in_float64():
    """70 free tails on two waves and a current for 1 s, in blocks and one at a time: the same
    forces at the same times (the fast tier's sine and cosine are its own polynomials)."""
    fast = on_the_sea(model.LANES + 6)
    if not fast.uses_blocks(fast.n_kites):
        pytest.fail(f"the fast tier should step this flock in blocks here: {native.status().reason}")
    ref = on_the_sea(fast.n_kites, use_native=False)
    assert not ref.uses_blocks(ref.n_kites)
    fly(fast, 1.0)
    fly(ref, 1.0)
    assert fast.counts.events.sum() == 0 == ref.counts.events.sum()
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-10)  # measured 2e-13 m
    np.testing.assert_allclose(fast.v, ref.v, rtol=0, atol=1e-8)
    moved = np.abs(fast.x - on_the_sea(fast.n_kites).x).max()
    assert moved > 0.05  # m: the waves and the current did move them


def test_the_fast_tier_in_float32_rides_the_water_within_a_tenth_of_a_millimetre_of_float64():
    fast = on_the_sea(model.LANES + 6, dtype=np.float32)
    assert fast.uses_blocks(fast.n_kites)
    ref = on_the_sea(fast.n_kites, use_native=False)
    fly(fast, 0.5)
    fly(ref, 0.5)
    assert np.max(np.abs(fast.x.astype(float) - ref.x)) < 1e-4


def surface_offset(flock: Flock) -> np.ndarray:
    """(K, N) each point's height over the surface under it, m."""
    x = flock.x.astype(float)
    return x[..., 2] - flock.water.height(x[..., 0], x[..., 1], flock.wave_epoch + flock.time)


def test_a_crepe_tail_floats_on_the_waves_and_drifts_with_the_current():
    """10 s on the shipped scene's waves; measured: the points within 0.3 mm of the surface, the
    tails drifting at 0.19 m/s in the 0.2 m/s current (the waves' own drift and the air's skin
    friction nearly cancel)."""
    flock = on_the_sea(2)
    fly(flock, 4.0)
    start_x, start_t = flock.x[:, :, 0].mean(axis=1).astype(float), flock.time
    worst = 0.0
    for _ in range(6):
        fly(flock, 1.0)
        worst = max(worst, float(np.abs(surface_offset(flock)).max()))
    assert worst < 0.03  # m: within 3 cm of the moving surface
    drift = (flock.x[:, :, 0].mean(axis=1) - start_x) / (flock.time - start_t)
    np.testing.assert_allclose(drift, 0.2, rtol=0.1)
    assert flock.counts.events.sum() == 0


def test_a_teflon_tail_sinks_to_the_floor_and_a_crepe_one_does_not():
    flat = dataclasses.replace(SEA, waves=(), current=(0.0, 0.0, 0.0), level=0.5)
    teflon = on_the_sea(1, sea=flat, spec=FREE.replace(material_density=2200.0), planes=(floor(0.0),))
    crepe = on_the_sea(1, sea=flat, spec=FREE, planes=(floor(0.0),))
    fly(teflon, 30.0)
    fly(crepe, 30.0)
    assert np.all(teflon.x[0, :, 2] < 1e-3)  # on the floor, half a metre down
    assert teflon.x[0, :, 2].min() > -1e-3
    offset = surface_offset(crepe)
    assert np.all(offset < 0) and offset.min() > -crepe.spec.material_thickness  # floating, within its thickness
    speed = np.linalg.norm(crepe.v[0].astype(float), axis=1).max()
    assert speed < 1e-3  # m/s: afloat in still water, at rest


def test_water_that_no_kite_reaches_changes_nothing():
    """A sea far below the kites: the same flight, bit for bit, in both tiers (its force is not
    evaluated above the highest crest)."""
    deep = dataclasses.replace(SEA, level=-50.0)
    for native_tier in (False, True):
        heads = [(0.0, 2.0 * k, 3.0) for k in range(model.LANES)]
        dry = Flock(KiteSpec(), heads=heads, dtype=np.float32, wind=(1.0, 0.0, 0.0), use_native=native_tier)
        wet = Flock(KiteSpec(), heads=heads, dtype=np.float32, wind=(1.0, 0.0, 0.0), use_native=native_tier,
                    water=deep)  # fmt: skip
        fly(dry, 0.3)
        fly(wet, 0.3)
        np.testing.assert_array_equal(dry.x, wet.x)
        assert np.abs(dry.x - Flock(KiteSpec(), heads=heads, dtype=np.float32).x).max() > 0.01


def test_the_water_does_not_change_the_auto_step():
    assert Flock(FREE, heads=[(0, 0, 0)], water=SEA).dt == Flock(FREE, heads=[(0, 0, 0)]).dt


def test_implicit_euler_floats_a_tail_too():
    """The water's drag is in backward Euler's Jacobian: at its 5 ms step a tail settles afloat."""
    flat = dataclasses.replace(SEA, waves=())
    flock = on_the_sea(1, sea=flat, integrator="implicit_euler")
    fly(flock, 5.0)
    assert np.abs(surface_offset(flock)).max() < 0.01
    np.testing.assert_allclose(flock.v[0, :, 0].astype(float).mean(), 0.2, rtol=0.1)


SCENE = """
[water]
level = 1.0
current = [0.2, 0.0]
[[water.waves]]
amplitude = 0.02
wavelength = 4.0
direction = [1.0, 0.0]
[[kites]]
name = "a"
head = [0.0, 0.0, 1.0]
pinned = "none"
"""


def test_a_scene_file_gives_its_flocks_the_water():
    scene = parse_scene(SCENE)
    assert scene.water.level == 1.0 and scene.water.waves[0].wavelength == 4.0
    from kite.scene import scene_flocks

    ((flock, names),) = scene_flocks(scene)
    assert flock.water == scene.water and names == ["a"]


@pytest.mark.parametrize(
    "change, key",
    [
        (("current = [0.2, 0.0]", "current = [0.2, nan]"), "water.current"),
        (("amplitude = 0.02", "amplitude = 2.0"), "water.waves[0].amplitude"),
        (("wavelength = 4.0", "wavelength = 0.0"), "water.waves[0].wavelength"),
        (("direction = [1.0, 0.0]", "direction = [0.0, 0.0]"), "water.waves[0].direction"),
        (("level = 1.0", "level = 1.0\nsalt = 3"), "water.salt"),
        (("level = 1.0", 'level = "high"'), "water.level"),
        (("direction = [1.0, 0.0]", "direction = [1.0, 0.0]\n[[water.waves]]\namplitude = 0.01"),
         "water.waves[1].wavelength"),
    ],
)  # fmt: skip
def test_a_bad_water_table_is_a_one_line_error_naming_its_key(change, key):
    with pytest.raises(SceneError) as caught:
        parse_scene(SCENE.replace(*change), "sea.toml")
    assert caught.value.key == key
    assert str(caught.value).startswith(f"sea.toml: {key}: ") and "\n" not in str(caught.value)
