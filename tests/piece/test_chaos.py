"""`kites chaos --quick`: every fault against one live piece (real `kites up`, router, workers,
viewer, headless chromium), run once for the module; each test reads what it measured.

The browser faults need the viewer to drop a frozen client and to bring back an unfocused tab
(viser alone does neither); until it does, their tests pin down that the fault was really done
and measured: chromium stopped and the viewer's memory read, the tab without focus and its
connection lost.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests import fabric

CHAOS = [sys.executable, "-m", "piece.cli", "chaos"]
FAULTS = ["worker-sigkill", "router-restart", "link-cut", "browser-frozen", "tab-unfocused"]


@pytest.fixture(scope="module")
def faults(tmp_path_factory) -> dict[str, dict]:
    out = tmp_path_factory.mktemp("chaos") / "chaos.json"
    done = subprocess.run([*CHAOS, "--quick", "--kites", "6", "--json", str(out)], cwd=fabric.ROOT,
                          capture_output=True, text=True, timeout=420)  # fmt: skip
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    report = json.loads(out.read_text())
    assert [f["fault"] for f in report["faults"]] == FAULTS
    for f in report["faults"]:
        assert {"fault", "recovered", "recovery_s"} <= set(f)
        assert "error" not in f, f
    return {f["fault"]: f for f in report["faults"]}


def test_a_killed_worker_leaves_the_viewer_within_1_s_and_flies_again_within_5_s(faults):
    f = faults["worker-sigkill"]
    assert f["recovered"], f
    assert f["vanished_from_viewer_s"] <= 1.0 and f["recovery_s"] <= 5.0
    assert f["liveliness_lost_s"] <= f["vanished_from_viewer_s"]  # the viewer follows the token
    assert f["frames_again_s"] <= f["recovery_s"]


def test_after_a_router_restart_everyone_reconnects_within_5_s_in_the_stored_wind(faults):
    f = faults["router-restart"]
    assert f["recovered"], f
    assert f["wind_kept"] and f["wind_stored_after"] == f["wind_before"]
    assert all(w == f["wind_before"] for w in f["wind_of_workers_after"].values())
    assert max(f["workers_frames_again_s"].values()) <= 5.0 and f["viewer_draws_again_s"] <= 5.0


def test_a_10_s_cut_heals_by_itself(faults):
    f = faults["link-cut"]
    assert f["recovered"], f
    assert f["cut_s"] >= 10.0 and f["wind_kept"]


def test_a_frozen_browser_is_measured_while_the_scene_streams(faults):
    f = faults["browser-frozen"]
    assert f["chromium_processes_stopped"] > 0
    assert f["viewer_rss_before_mb"] > 10 and len(f["viewer_rss_mb_every_5s"]) >= 3
    assert f["other_client_still_drawn"]  # one frozen client does not stall the others
    dropped = f["dropped_s"] is not None and f["dropped_s"] <= 30.0
    assert f["recovered"] == (dropped and f["viewer_rss_growth_fraction"] <= 0.10)


def test_an_unfocused_tab_loses_the_viewer_and_is_measured_for_its_return(faults):
    f = faults["tab-unfocused"]
    assert f["page_had_focus"] is False and f["page_still_without_focus"]
    assert f["page_saw_the_loss_s"] is not None
    assert f["recovered"] == (f["page_connected_again_s"] is not None and f["page_connected_again_s"] <= 30.0)
