"""`kites bench collisions` in its --smoke configuration: the JSON rows the issue names, for each
mode, with what holds however short the flight: two real workers over a real router on loopback."""

from __future__ import annotations

import json

from piece.cli import main


def test_bench_collisions_reports_a_row_per_mode_and_size_with_the_named_fields(tmp_path):
    out, png = tmp_path / "nested" / "collisions.json", tmp_path / "collisions.png"
    assert main(["bench", "collisions", "--smoke", "--json", str(out), "--plot", str(png)]) == 0
    result = json.loads(out.read_text())
    rows = result["rows"]
    named = {"mode", "delay_ms", "kites", "penetrating_frames", "fps", "collision_us_per_kite_step"}
    assert all(named <= set(r) for r in rows)
    assert {(r["mode"], r["kites"]) for r in rows if r["delay_ms"] == 0} == {
        ("off", 2), ("within", 2), ("off", 8), ("within", 8), ("async", 2), ("sync", 2),
    }  # fmt: skip
    by = {(r["mode"], r["kites"]): r for r in rows}
    assert by[("off", 8)]["collision_us_per_kite_step"] == 0 and by[("off", 8)]["contacts"] == 0
    assert by[("within", 8)]["collision_us_per_kite_step"] > 0
    for mode in ("async", "sync"):
        r = by[(mode, 2)]
        assert r["workers_reporting"] == 2 and r["remote_kites"] >= 1, r  # the two workers' kites are near
        assert 0 < r["fps"] <= 61 and r["penetrating_frames"] is not None
        # watched for a number of frames (the smoke plan's 4 s of sim time), not for a wall time
        assert r["seconds"] >= 4.0 and r["wall_seconds"] < 30.0, r
    assert by[("sync", 2)]["lockstep_wait_ms"] is not None
    assert png.stat().st_size > 10_000


def test_bench_collisions_refuses_a_link_list_that_is_not_numbers(capsys):
    import pytest

    for bad in ("fifty", "-5", "0,,50"):
        with pytest.raises(SystemExit) as e:
            main(["bench", "collisions", "--between-only", "--delays", bad])
        assert e.value.code == 2
        assert "--delays" in capsys.readouterr().err
