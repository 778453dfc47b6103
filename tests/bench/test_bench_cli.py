"""The benchmark commands, run in-process through `kites` in their tiny --smoke configuration.

These pin down what the JSON promises and that the numbers are sane; they never assert timings
(the machine is shared, so only the fields and the physics are checked).
"""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from bench import accuracy, release
from kite.model import LANES, step_cost
from kite.topology import build_topology
from piece.cli import main


def _run(tmp_path, *command: str) -> dict:
    out = tmp_path / "nested" / "result.json"  # the parent does not exist yet
    assert main([*command, "--smoke", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_accuracy_reports_error_cost_and_stability_per_integrator_and_dt(tmp_path):
    png = tmp_path / "plots" / "frontier.png"
    out = tmp_path / "accuracy.json"
    assert main(["bench", "accuracy", "--smoke", "--json", str(out), "--plot", str(png)]) == 0
    result = json.loads(out.read_text())

    rows = result["rows"]
    assert {r["integrator"] for r in rows} == {"euler", "rk4"}
    for r in rows:
        assert {"integrator", "dt", "rms_error_m", "cpu_s_per_sim_s", "stable"} <= set(r)
        assert isinstance(r["stable"], bool)
        assert r["dt"] > 0 and r["cpu_s_per_sim_s"] > 0
        if r["stable"]:
            assert 0 <= r["rms_error_m"] < 0.01
    by = {(r["integrator"], r["dt"]): r for r in rows}
    for dt in {r["dt"] for r in rows}:
        assert by[("rk4", dt)]["rms_error_m"] < by[("euler", dt)]["rms_error_m"]
    # Euler's error halves with the step: first order.
    e_small, e_large = (by[("euler", dt)]["rms_error_m"] for dt in sorted({r["dt"] for r in rows}))
    assert 1.6 < e_large / e_small < 2.5

    assert set(result["summary"]) == {"euler", "rk4"}
    for s in result["summary"].values():
        assert {"order", "max_stable_dt", "predicted_stable_dt"} <= set(s)
        assert s["predicted_stable_dt"] > 0
    assert result["summary"]["euler"]["order"] == pytest.approx(1.0, abs=0.2)
    assert result["reference"]["error_estimate_m"] < 1e-9
    assert png.stat().st_size > 10_000


def test_capacity_reports_steps_per_second_and_realtime_kites(tmp_path):
    result = _run(tmp_path, "bench", "capacity")

    assert {(r["kites"], r["threads"]) for r in result["rows"]} == {(k, t) for k in (1, 4, LANES) for t in (1, 2)}
    for r in result["rows"]:
        assert r["steps_per_s"] > 0
        assert r["kite_steps_per_s"] == pytest.approx(r["kites"] * r["steps_per_s"])
    assert isinstance(result["realtime_kites"], int) and result["realtime_kites"] >= 1
    # Half asleep: each point of its search had exactly half its kites asleep after the timing.
    assert isinstance(result["realtime_kites_half_asleep"], int) and result["realtime_kites_half_asleep"] >= 2
    assert result["realtime_half_asleep_search"]
    for p in result["realtime_half_asleep_search"]:
        assert p["kites_asleep"] == p["kites"] // 2
    assert all(p["kites_asleep"] == 0 for p in result["realtime_search"])  # the release scene never sleeps
    sleeping = result["sleeping_cost"]
    assert sleeping["asleep_after"] == sleeping["kites"] and sleeping["flying_asleep_after"] == 0
    assert result["sleeping_cost_ratio"] == pytest.approx(sleeping["s_per_call_asleep"] / sleeping["s_per_call_flying"])
    assert 0 < result["sleeping_cost_ratio"] and isinstance(result["floors"]["sleeping_cost_le_tenth"], bool)
    doubled = result["doubled_by_sleep"]
    assert doubled["kites_flying"] == result["realtime_kites"] and doubled["asleep_after"] == doubled["kites_flying"]
    assert doubled["ratio"] > 0 and len(doubled["steps_per_s_flying"]) == len(doubled["steps_per_s_half_asleep"])
    assert 0 < result["realtime_rms_error_m"] < 1e-3
    assert 0 < result["realtime_rms_error_m_blocks"] < 1e-3
    # This machine has a C compiler (./kites test installs one), so blocks step in kite/native.
    assert result["block_kernel"] == "native", result["block_kernel_status"]
    assert result["midpoint_steps_per_s_1_kite_1_thread"] > 0
    assert set(result["midpoint_steps_per_s_1_kite_1_thread_by_dtype"]) == {"float32", "float64"}
    assert result["integrator"] == "verlet" and result["dtype"] == "float32"

    # The distance from this CPU's limits: counted work per kite step against peaks measured in the run.
    lim = result["limits"]
    spec = release.quick_kite()
    topo = build_topology(spec)
    # float32 in the C block step: 1/|d| from the estimate and a Newton step
    cost = {"per kite": step_cost(spec, topo, "reference"), "blocks (native)": step_cost(spec, topo, "fast")}
    assert cost["blocks (native)"][1] < cost["per kite"][1]  # registers, not scratch
    assert (lim["flops_per_kite_step"], lim["core_bytes_per_kite_step"]) == cost["per kite"]
    assert (lim["block_flops_per_kite_step"], lim["block_core_bytes_per_kite_step"]) == cost["blocks (native)"]
    assert 0 < lim["state_bytes_per_kite_step"] < min(cost["per kite"][1], cost["blocks (native)"][1])
    assert [p["threads"] for p in lim["peaks"]] == [1, 2]
    for p in lim["peaks"]:
        assert min(p["flop_s"], p["l1_bytes_s"], p["l2_bytes_s"], p["memory_bytes_s"]) > 0  # no timings: shared machine
    peaks = {p["threads"]: p for p in lim["peaks"]}
    by = {(r["kites"], r["threads"]): r for r in result["rows"]}
    for r in lim["rows"]:
        rate = by[(r["kites"], r["threads"])]["kite_steps_per_s"]
        assert r["kernel"] == ("blocks (native)" if r["kites"] >= r["threads"] * LANES // 2 else "per kite")
        flops, core_bytes = cost[r["kernel"]]
        assert r["flop_s"] == pytest.approx(flops * rate)
        assert r["flop_fraction"] == pytest.approx(r["flop_s"] / peaks[r["threads"]]["flop_s"])
        assert r["l2_fraction"] == pytest.approx(core_bytes * rate / peaks[r["threads"]]["l2_bytes_s"])


def test_stress_reports_stability_with_and_without_guard_and_stable_dt(tmp_path):
    result = _run(tmp_path, "stress")

    fields = {
        "integrator",
        "k",
        "dt",
        "wind_m_s",
        "point_mass_kg",
        "stable_without_guard",
        "stable_with_guard",
        "guard_events",
        "unrecovered",
    }
    for r in result["rows"]:
        assert fields <= set(r)
        assert isinstance(r["stable_without_guard"], bool) and isinstance(r["stable_with_guard"], bool)
        # What is stable without the guard never trips it.
        if r["stable_without_guard"]:
            assert r["stable_with_guard"] and r["guard_events"] == 0
    small = [r for r in result["rows"] if r["dt"] < 5e-4]
    assert small and all(r["stable_without_guard"] for r in small)  # well inside verlet's ~0.63 ms

    [limit] = result["stable_dt"]
    assert {"integrator", "k", "point_mass_kg", "predicted_stable_dt", "observed_stable_dt", "ratio"} <= set(limit)
    assert 0.5 < limit["ratio"] < 2


def test_stress_rejects_unknown_integrators(tmp_path):
    assert main(["stress", "--smoke", "--integrators", "leapfrog"]) == 2


def test_write_json_creates_folders_and_writes_non_finite_numbers_as_null(tmp_path):
    path = release.write_json(tmp_path / "a" / "b.json", {"x": math.nan, "y": np.float32(1.5), "z": [math.inf, 2]})
    assert json.loads(path.read_text()) == {"x": None, "y": 1.5, "z": [None, 2]}


def test_swept_steps_divide_the_flight_exactly():
    for dt in release.log_dts(5e-7, 1e-2, 8):
        n = release.T_END / dt
        assert abs(n - round(n)) < 1e-6


def test_observed_order_is_the_log_log_slope():
    points = [(dt, 3.0 * dt**2) for dt in (1e-4, 2e-4, 4e-4)]
    assert accuracy.observed_order(points) == pytest.approx(2.0)
    assert accuracy.observed_order(points[:1]) is None


def test_peers_fly_the_same_kite_and_name_the_missing_ones(tmp_path, capsys):
    from bench import peers

    result = _run(tmp_path, "bench", "peers")
    out = capsys.readouterr().out

    absent = {impl for impl, module in peers.NEEDS.items() if importlib.util.find_spec(module) is None}
    assert set(result["missing"]) == absent
    for impl in absent:  # in CI, where the peers extra is not installed
        assert f"{impl}: not installed" in out and "pip install -e .[peers]" in out
    assert result["failed"] == {}
    rows = result["rows"]
    assert {r["impl"] for r in rows} == set(peers.IMPLS) - absent
    assert {"ours", "numpy"} <= {r["impl"] for r in rows}
    for r in rows:
        assert {"impl", "kites", "steps_per_s", "compile_s", "max_diff_m"} <= set(r)
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0 and r["cpu_us_per_kite_step"] > 0
        assert r["steps"] == round(result["t_end_s"] / result["dt"])
        # The same model: every implementation ends within a few float32 spacings of ours.
        assert 0 <= r["max_diff_m"] < 1e-4
    assert all(r["max_diff_m"] == 0 for r in rows if r["impl"] == "ours")
    assert 0 < result["ours_float32_vs_float64_max_diff_m"] < 1e-4


def test_numpy_peer_matches_our_kernels_force_for_force():
    from bench.peers_numpy import NumpyKites
    from bench.peers_scene import peer_scene

    # Soft springs, so that a float32 spring force is not mostly the round-off of L - L0; the
    # peers are written in the paper's air.
    spec = release.with_stiffness_and_mass(release.quick_kite(), 20.0, 0.007).replace(spring_damping=0.05, air="paper")
    flock = release.release(spec, "verlet", "auto", dtype=np.float64, n_kites=3)
    flock.step(40)  # a moving, stretched, tilted state with every force at work
    peer = NumpyKites(peer_scene(spec, 3))
    ours = flock.forces() * flock.topology.inv_mass[None, :, None]
    theirs = peer.accelerations(flock.x, flock.v)  # float64 in: only its float32 constants round
    assert np.allclose(theirs, ours, rtol=0, atol=1e-4 * np.abs(ours).max())
    assert np.all(theirs[:, flock.topology.pinned] == 0)
