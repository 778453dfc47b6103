"""`kites bench e2e`: the bisection, and one real try of the whole piece (kites up, an emulated page)."""

from __future__ import annotations

import json

import pytest

from bench.e2e import camera_seeing_all, kite_heads
from bench.search import largest_passing
from kite import codec
from piece.cli import main
from sim.view import Views, look_at_wxyz


@pytest.mark.parametrize("limit", [0, 1, 7, 30, 49, 50, 137, 600, 999, 1000, 5000])
def test_the_bisection_finds_the_largest_passing_count_to_within_the_step(limit):
    calls = []

    def passes(n: int) -> bool:
        calls.append(n)
        return n <= limit

    best, tried = largest_passing(50, 1000, 25, passes)
    assert tried == calls and len(set(tried)) == len(tried)  # each count tried once
    if limit == 0:
        assert best == 0 and tried == [50, 25, 12, 6, 3, 1]
    elif limit < 50:  # down by halves, then up to within a quarter of what passed
        assert best <= limit < best + max(1, best // 4) and tried[0] == 50
        assert len(tried) <= 12
    elif limit >= 1000:
        assert best == 1000 and tried == [50, 1000]
    else:
        assert best <= limit < best + 25
        assert len(tried) <= 2 + 6  # log2(950 / 25) halvings


@pytest.mark.parametrize("kites", [4, 100, 1000])
def test_the_clients_camera_sees_every_kite_of_the_layout(kites):
    heads = kite_heads(kites)
    assert len(heads) == kites
    position, look_at = camera_seeing_all(kites)
    camera = codec.Camera(position, look_at_wxyz(position, look_at), 1.0, look_at, 0.0, 16 / 9)
    views = Views()
    views.camera("c", camera)
    views.display("c", alive=True)
    # Every head and the farthest a 9.14 m tail can reach from it, in any direction.
    for reach in ([0, 0, 0], [9.2, 0, 0], [-9.2, 0, 0], [0, 9.2, 0], [0, -9.2, 0], [0, 0, -9.2]):
        assert views.visible(heads + reach, [0.0] * kites).all()


def test_one_try_of_the_whole_piece_reports_the_workers_and_the_client(tmp_path):
    out = tmp_path / "nested" / "e2e.json"
    assert main(["bench", "e2e", "--smoke", "--json", str(out)]) == 0
    result = json.loads(out.read_text())

    assert {"kites", "sim_realtime_factor", "viewer_fps"} <= set(result)
    assert result["tried"][0] == 4 and (result["tried"] == [4]) == (result["kites"] == 4)  # down only if 4 failed
    assert 0 <= result["kites"] <= 4
    row = result["rows"][0]
    assert row["kites"] == 4
    assert row["kites_seen_by_viewer"] == 4 and row["errors"] == []
    assert row["kites_unseen"] == 0  # the client's camera counts and sees them all: nothing skipped
    assert row["sim_realtime_factor"] > 0.5 and row["worker_frames_per_kite_s"] > 30
    assert row["viewer_fps"] > 10 and row["client_bytes_per_s"] > 0
    assert row["viewer_ticks_per_s"] > 10  # from the viewer's --report, through kites up --json
    assert row["passed"] == (result["kites"] == 4)


@pytest.mark.parametrize(
    ("args", "named"),
    [(["--range", "10", "5"], "--range"), (["--range", "0", "5"], "--range"), (["--seconds", "nan"], "--seconds"),
     (["--step", "0"], "--step")],
)  # fmt: skip
def test_bad_values_are_one_line_naming_the_option_and_status_2(args, named, capsys):
    assert main(["bench", "e2e", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"kites bench e2e: {named}: must be") and err.count("\n") == 1
