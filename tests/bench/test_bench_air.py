"""`kites bench air` in its --smoke configuration (what its JSON promises, and the physics that holds
however short the flights), its straight-sheet arithmetic, and `kites bench accuracy --scene`."""

from __future__ import annotations

import json
import math

import pytest

from bench import accuracy, air
from kite.spec import KiteSpec
from piece.cli import main
from tests.rig import ROOT


def test_bench_air_reports_every_floor_with_the_numbers_behind_it(tmp_path):
    out, png = tmp_path / "nested" / "air.json", tmp_path / "air.png"
    assert main(["bench", "air", "--smoke", "--json", str(out), "--plot", str(png)]) == 0
    result = json.loads(out.read_text())
    assert set(result["floors"]) == {
        "headings_smallest_over_largest_ge_third", "reversal_relative_at_least_twice_as_fast",
        "floor_deepest_le_1mm", "floor_resting_speed_lt_1mm_s", "floor_auto_dt_unchanged",
        "speed_ratio_ge_0_85", "fast_tier_runs_every_force",
    }  # fmt: skip
    headings = result["headings"]
    for name in air.AIRS:
        assert set(headings[name]["offset_m"]) == {str(h) for h in air.HEADINGS_DEG}
        assert headings[name]["guard_events"] == 0
    # even in a second the relative air carries the edge-on tail and the paper's does not
    assert headings["relative"]["offset_m"]["90"] > 10 * abs(headings["paper"]["offset_m"]["90"])
    assert len(headings["edge_on_by_force_m"]) == 4
    assert {(r["speed_m_s"], r["side"]) for r in result["tilt"]["rows"]} == {
        (s, side) for s in (1.0, 4.0) for side in ("face_on", "edge_on")
    }
    floor = result["floor"]
    assert floor["deepest_below_floor_m"] <= 1e-3 and floor["guard_events"] == 0
    assert floor["auto_dt_with_floor"] == floor["auto_dt_without_floor"]
    assert result["floors"]["floor_deepest_le_1mm"] and result["floors"]["floor_auto_dt_unchanged"]
    speed = result["speed"]
    assert set(speed["configs"]) == {air.BASE, air.WITH, air.RESTING}
    assert all(c["fast_tier"] and c["guard_events"] == 0 for c in speed["configs"].values())
    assert speed["configs"][air.RESTING]["points_on_the_floor"] > 0.5
    assert png.stat().st_size > 10_000


def test_a_straight_sheet_settles_where_the_normal_load_cancels_gravitys():
    spec = KiteSpec()
    weight = spec.areal_density * spec.gravity  # N/m^2
    tilts = air.sheet_tilts(spec, 1.0)
    # the paper's linear pressure alone: tan a = mu_w U / (rho_A g)
    assert math.tan(math.radians(tilts["face_on"]["model_paper"])) == pytest.approx(2.0 / weight, rel=1e-9)
    # the relative air adds its drag, 20 1/s x 45 g/m2 = 0.9 N s/m^3, to the normal load
    assert math.tan(math.radians(tilts["face_on"]["model_relative"])) == pytest.approx(2.9 / weight, rel=1e-6)
    # a flat plate's quadratic pressure is weaker at 1 m/s than the linear law matched at 3 m/s
    assert tilts["face_on"]["flat_plate"] < tilts["face_on"]["model_paper"]
    # edge-on, real air's skin friction barely tilts it; the paper's air not at all
    assert tilts["edge_on"]["flat_plate"] < 2.0 and tilts["edge_on"]["model_paper"] == 0.0


def test_the_accuracy_sweep_runs_on_a_scene_files_first_kite():
    sweep = accuracy.on_scene(accuracy.smoke_sweep(), str(ROOT / "scenes" / "igrid2002.toml"))
    assert sweep.spec.air == "relative" and sweep.spec.rows == 5
    assert sweep.head == (1.1591, 0.3106, 2.6) and sweep.heading == pytest.approx(math.radians(15.0))
    assert sweep.wind == pytest.approx((1 / math.sqrt(2), 1 / math.sqrt(2), 0.0))
    assert [p.normal for p in sweep.planes] == [(0.0, 0.0, 1.0)]
    assert sweep.setting["planes"] == sweep.planes


def test_bench_accuracy_refuses_a_bad_scene_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[kite]\nair = "water"\n[[kites]]\nname = "a"\nhead = [0, 0, 2]\n')
    assert main(["bench", "accuracy", "--smoke", "--scene", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {bad}: kite.air: must be one of relative, paper, got 'water'"
