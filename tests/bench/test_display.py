"""`kites bench display --smoke`: a real source, router, viewer and emulated page, pinned to their cores."""

from __future__ import annotations

import json
import os

import pytest

from piece.cli import main


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="kites bench display needs two cores to pin to")
def test_one_try_of_the_display_chain_reports_what_the_issue_names(tmp_path):
    out = tmp_path / "nested" / "display.json"
    before = os.sched_getaffinity(0)
    try:
        assert main(["bench", "display", "--smoke", "--json", str(out)]) == 0
    finally:
        os.sched_setaffinity(0, before)  # the benchmark pins its own process to the source's core
    result = json.loads(out.read_text())
    assert {"rows", "max_kites"} <= set(result)
    row = result["rows"][0]
    assert row["kites"] == 8 and result["tried"][0] == 8
    for field in ("viewer_fps", "client_fps", "frames_drawn_fraction", "router_cpu", "viewer_cpu"):
        assert field in row
    assert row["kites_drawn"] == 8  # the viewer showed every kite of the source
    assert row["source_fps"] > 50 and row["viewer_fps"] > 10 and row["client_fps"] > 10
    assert 0.9 < row["frames_drawn_fraction"] <= 1.0  # by sequence numbers, over loopback
    assert 0 < row["viewer_cpu"] < 1.5 and 0 <= row["router_cpu"] < 1.0
    assert row["passed"] == (result["max_kites"] == 8)


@pytest.mark.parametrize(("args", "named"), [(["--range", "10", "5"], "--range"), (["--seconds", "nan"], "--seconds"),
                                             (["--step", "0"], "--step")])  # fmt: skip
def test_bad_values_are_one_line_naming_the_option_and_status_2(args, named, capsys):
    assert main(["bench", "display", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"kites bench display: {named}: must be") and err.count("\n") == 1
