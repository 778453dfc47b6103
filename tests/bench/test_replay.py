"""`kites bench replay --smoke`: a real piece recorded, replayed into a real router and compared; what its
JSON promises. Timings are not asserted (the machine is shared): the bytes and the counts are."""

from __future__ import annotations

import json

from piece.cli import main


def test_replay_reports_identity_timing_and_the_recorder_against_a_plain_subscriber(tmp_path):
    out, png = tmp_path / "replay.json", tmp_path / "plots" / "replay.png"
    assert main(["bench", "replay", "--smoke", "--json", str(out), "--plot", str(png)]) == 0
    result = json.loads(out.read_text())
    (row,) = result["rows"]
    assert row["kites"] == 12 and row["keys"] >= 12 + 4 + 4  # scene entries, streams and statuses of 4 sites
    assert row["keys_identical"] == row["keys"] and row["keys_differing"] == 0 and row["samples_missing"] == 0
    assert row["extra_are_the_clean_up"] and row["samples"] > 4 * 60 * 2  # 4 streams at 60 fps, 2 s or more
    timing = row["timing_error_ms"]
    assert 0 <= timing["p50"] <= timing["p99"] <= timing["max"]
    assert row["replay"]["sent"] >= row["samples"] and row["replay"]["passes"] == 1
    long = result["long"]
    assert long["kites"] == 12 and long["frames_plain_in_window"] > 12 * 60 * 3
    assert long["kites_missing_from_file"] == 0 and 0 <= long["loss"] < 1
    assert 0 < long["file_bytes"] and long["bytes_per_kite_minute"] > 0
    assert long["recorder_summary"]["kites"] == 12
    assert {"lossless_12_kites", "timing_p99_le_2ms_12_kites", "recorder_loss_lt_0_1_percent",
            "file_le_wire_bytes"} == set(result["floors"])  # fmt: skip
    assert png.stat().st_size > 10_000
