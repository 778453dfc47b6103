"""`kites bench water` in its --smoke configuration: what its JSON promises, and what holds however
short the flight."""

from __future__ import annotations

import json

from piece.cli import main


def test_bench_water_reports_every_floor_with_the_numbers_behind_it(tmp_path):
    out, png = tmp_path / "nested" / "water.json", tmp_path / "water.png"
    assert main(["bench", "water", "--smoke", "--json", str(out), "--plot", str(png)]) == 0
    result = json.loads(out.read_text())
    assert set(result["floors"]) == {
        "zero_guard_events", "floating_within_3cm_of_surface", "drift_within_10pct_of_current",
        "fast_tier_steps_water",
    }  # fmt: skip
    sea = result["sea"]
    assert sea["scene"] == "scenes/sea-tails.toml" and sea["kites"] == 10 and sea["floating_kites"] == 5
    assert sea["guard_events"] == 0
    assert set(sea["drift"]["by_kite_m_s"]) == {f"drift-{k}" for k in range(1, 6)}
    assert sea["drift"]["current_m_s"] == 0.2 and sea["drift"]["stokes_drift_m_s"] > 0
    # the Teflon tails sink from the surface at 1 m: in two seconds they are below it
    assert set(sea["sunk_highest_point_m"]) == {"teflon-1", "teflon-2"}
    assert all(z < 1.0 for z in sea["sunk_highest_point_m"].values())
    speed = result["speed"]["configs"]
    assert set(speed) == {"no water", "water far below", "afloat on the sea"}
    assert speed["water far below"]["wet_points"] == 0 and speed["afloat on the sea"]["wet_points"] > 0.9
    assert all(c["fast_tier"] for c in speed.values())
    assert png.stat().st_size > 10_000
