"""kite/native: the C block step (the fast tier), its build, its layout, its work planes, and
the fall-back to the reference tier."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from kite import kernels, model, native
from kite.flock import Flock
from kite.spec import KiteSpec

BLOCK_KITES = model.LANES + 6  # a full block and a partial one


def loaded() -> native.Native:
    status = native.status()
    if status.lib is None:
        pytest.fail(f"the native block kernel should build here (./kites test installs gcc): {status.reason}")
    return status


def flock(dtype, block_step=None, **spec) -> Flock:
    heads = [(2.0 * (k % 10), 2.0 * (k // 10), 10.0) for k in range(BLOCK_KITES)]
    f = Flock(KiteSpec(**spec), heads=heads, dtype=dtype, wind=(3.0, 1.0, 0.5), use_native=block_step is not None)
    if block_step is not None:
        f._block_step = block_step  # this build's instead of the process's
        assert f.uses_blocks(f.n_kites)
    return f


def test_the_c_structs_have_the_layout_of_the_model_tables():
    status = loaded()
    want = native.expected_layout()
    assert status.layout("f32") == want == status.layout("f64")
    assert want["params_size"] == model.N_PARAMS and want["geometry_size"] == model.BLOCK_RECORD.itemsize
    # every param and every real geometry field of the tables is in the header the library is built from
    header = model.c_header()
    assert all(f"({p.name}" in header for p in model.PARAMS) and all(
        f"REAL({f.name})" in header for f in model.REAL_FIELDS
    )


def test_a_library_built_from_other_tables_is_refused_with_the_reason(tmp_path, monkeypatch):
    """A build whose structs do not match the tables (here: a param the tables no longer have)
    must not be called: ``load`` refuses it and names what differs."""
    loaded()
    extra = model.Param("stale", "", lambda s, c: 0.0, "a param of an older table")
    monkeypatch.setattr(model, "PARAMS", (*model.PARAMS, extra))
    path = native.build(cache_dir=tmp_path)
    monkeypatch.undo()
    refused = native.load(path)
    assert refused.lib is None and "layout is not kite/model.py's" in refused.reason and "params" in refused.reason


def test_flocks_step_in_the_native_kernel_when_it_builds():
    assert flock(np.float32, native.block_step(np.float32)).fast_tier
    assert Flock(KiteSpec(), heads=[(0, 0, 10.0)]).fast_tier
    assert Flock(KiteSpec(spring_damping=0.05), heads=[(0, 0, 10.0)]).fast_tier  # every force is in blocks
    assert not Flock(KiteSpec(), heads=[(0, 0, 10.0)], use_native=False).fast_tier
    assert not Flock(KiteSpec(), heads=[(0, 0, 10.0)], integrator="rk4").fast_tier  # only verlet has blocks


@pytest.mark.parametrize("dtype, atol", [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_the_avx2_build_flies_a_block_as_the_reference_tier_does(tmp_path, dtype, atol):
    """The build for CPUs without AVX-512 (8 float32 lanes, exact square roots), compiled here
    with AVX-512 turned off, against the reference tier. Only float64 grabs a head: the jolt
    grows float32's different roundings to centimetres."""
    loaded()
    path = native.build(extra_flags=("-mno-avx512f",), cache_dir=tmp_path)
    avx2 = native.load(path)
    assert avx2.vector_lanes == 8 and avx2.lib is not None
    suffix = "f32" if dtype == np.float32 else "f64"
    c, ref = flock(dtype, getattr(avx2.lib, f"kites_advance_block_{suffix}")), flock(dtype)
    assert c.fast_tier and not ref.fast_tier
    for call in range(6):
        if call == 2 and dtype == np.float64:
            for f in (c, ref):
                f.move_head(33, f.anchors[33, 0] + (0.3, -0.4, 0.0))
        c.step(30)
        ref.step(30)
    assert c.counts.events.sum() == 0 == ref.counts.events.sum()
    np.testing.assert_allclose(c.x, ref.x, rtol=0, atol=atol)
    assert np.max(np.abs(c.x - flock(dtype).x)) > 0.01  # m: they did fly (2.5 cm in 0.1 s)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_c_check_passes_and_fails_the_same_kites_as_the_reference_check(dtype):
    """The blow-up check the C block step runs before writing back, against ``kernels.kite_ok``
    on each lane's kite, on a block whose lanes are each hurt in one way (and a few left whole)."""
    status = loaded()
    f = flock(dtype, native.block_step(dtype))
    f.step(3)
    bg, p = f._bg, f.params(f.dt)
    perm, soff, sj, rest = (bg.arrays[name] for name in ("perm", "soff", "sj", "rest"))
    x = np.ascontiguousarray(np.repeat(f._x[0][:, perm].T[:, :, None], model.LANES, axis=2))  # (n, 3, LANES)
    v = np.ascontiguousarray(np.repeat(f._v[0][:, perm].T[:, :, None], model.LANES, axis=2))
    i, j = sj[soff[40]], 40  # a spring from point 40 (kernel order) to point i
    x[10, 0, 1] = np.nan
    x[11, 2, 2] = np.inf
    v[12, 1, 3] = -np.inf
    v[13, 0, 4] = np.nan
    v[14, 2, 5] = 1.01 * p[model.P_SPEED]  # just too fast
    v[15, 2, 6] = 0.99 * p[model.P_SPEED]  # just fast enough
    d = x[i, :, 7] - x[j, :, 7]
    x[i, :, 7] = x[j, :, 7] + d / np.linalg.norm(d) * 1.01 * p[model.P_STRETCH] * rest[soff[40]]  # too long
    x[i, :, 8] = x[j, :, 8] + d / np.linalg.norm(d) * 0.99 * p[model.P_STRETCH] * rest[soff[40]]  # not quite
    kite_order = np.argsort(perm)  # kernel point of each kite point
    expected = np.array(
        [
            kernels.kite_ok(x[kite_order, :, b].T.copy(), v[kite_order, :, b].T.copy(), f._g, p)
            for b in range(model.LANES)
        ]
    )
    got = np.zeros(model.LANES, np.uint8)
    check = getattr(status.lib, "kites_check_block_f32" if dtype == np.float32 else "kites_check_block_f64")
    check(p.ctypes.data, bg.address, x.ctypes.data, v.ctypes.data, got.ctypes.data)
    np.testing.assert_array_equal(got.astype(bool), expected)
    assert list(np.flatnonzero(~expected)) == [1, 2, 3, 4, 5, 7]


def test_the_work_planes_are_aligned_and_apart_modulo_4_kb():
    w = native.work_planes(3, 250, np.float32)
    assert w.shape == (3, 5, 250, 3, model.LANES) and not np.any(w)
    starts = [w[b, k].ctypes.data for b in range(3) for k in range(5)]
    assert all(s % 64 == 0 for s in starts)
    for b in range(3):
        offsets = [w[b, k].ctypes.data % native.PAGE for k in range(5)]
        assert len(set(offsets)) == 5 and len({o % 256 for o in offsets}) > 1
        assert all(w[b, k].flags.c_contiguous for k in range(5))
    w[2, 4, 249, 2, model.LANES - 1] = 1.0  # the last element is inside the buffer
    assert w.sum() == 1.0
    planes = native.plane_addresses(w)
    assert planes.shape == (3, 5) and [int(a) for a in planes[1]] == [w[1, k].ctypes.data for k in range(5)]


def test_the_build_is_cached_per_source_flags_compiler_and_cpu(tmp_path):
    loaded()
    first = native.build(cache_dir=tmp_path)
    stamp = first.stat().st_mtime_ns
    assert native.build(cache_dir=tmp_path) == first and first.stat().st_mtime_ns == stamp
    other = native.build(extra_flags=("-mno-avx512f",), cache_dir=tmp_path)
    assert other != first and sorted(p.name for p in tmp_path.iterdir()) == sorted([first.name, other.name])


def _kernel_in_child(env: dict) -> list[str]:
    code = (
        "from kite import native; from kite.flock import Flock; from kite.spec import KiteSpec;"
        "f = Flock(KiteSpec(), heads=[(0, 0, 10.0)] * 40); f.step(3);"
        "print(f.fast_tier, f.uses_blocks(40)); print(native.status().reason)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
        env={**os.environ, "NUMBA_NUM_THREADS": "1", **env},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return [*done.stdout.strip().splitlines(), done.stderr]


@pytest.mark.parametrize(
    "env, why",
    [
        ({"CC": "/nonexistent/cc"}, "no C compiler '/nonexistent/cc'"),
        ({"CC": "false"}, "false -O3 -march=native"),
        ({"KITES_NATIVE": "0"}, "KITES_NATIVE=0"),
    ],
    ids=["no-compiler", "compile-fails", "turned-off"],
)
def test_without_the_native_build_kites_step_one_at_a_time_and_one_line_says_why(tmp_path, env, why):
    kernel, reason, stderr = _kernel_in_child({"XDG_CACHE_HOME": str(tmp_path), **env})
    assert kernel == "False False"
    assert why in reason
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "the fast tier (kite/native) is not available, kites step one at a time" in lines[0]
    assert "Traceback" not in stderr
