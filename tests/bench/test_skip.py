"""`kites bench skip --smoke`: a real router and worker; a camera that sees half the kites roughly halves the frames."""

from __future__ import annotations

import json

from piece.cli import main


def test_skip_reports_bytes_with_all_and_half_of_the_kites_seen(tmp_path):
    out = tmp_path / "nested" / "skip.json"
    assert main(["bench", "skip", "--smoke", "--json", str(out)]) == 0
    result = json.loads(out.read_text())

    assert {"bytes_per_s_all_visible", "bytes_per_s_half_visible", "reduction"} <= set(result)
    views = result["views"]
    assert views["all"]["kites_unseen"] == 0
    assert views["half"]["kites_unseen"] == result["kites"] // 2
    assert result["bytes_per_s_all_visible"] > result["bytes_per_s_half_visible"] > 0
    assert result["reduction"] == 1 - result["bytes_per_s_half_visible"] / result["bytes_per_s_all_visible"]
    # Half the kites at 4 fps instead of 60: 0.47 of the frames when every frame arrives (frames sent
    # are not timings); fewer of the bytes, as a frame 15 frames on from the last costs more (bench/skip.py).
    assert 0.35 < result["frames_reduction"] < 0.5
    assert 0 < result["reduction"] < result["frames_reduction"]
    assert result["frame_rates"] == {"full": 60.0, "unseen": 4.0, "rest": 10.0}
