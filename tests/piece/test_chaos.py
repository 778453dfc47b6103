"""`kites chaos --quick`: every fault against one live piece (real `kites up`, router, workers,
viewer, headless chromium), run once for the module; each test reads what it measured.

The tests assert what happens (the kites vanish and fly again, everyone reconnects in the stored
wind, the frozen client is dropped, the tab comes back), within the harness's bounded watches;
the floors' timings (1 s, 5 s, 30 s) are the JSON's ``recovered``, measured by the benchmark
run (docs/bench/chaos.json): here they are only checked to agree with the times measured.

The browser faults are met by the viewer (viewer/watchdog.py drops a frozen client,
viewer/page.py makes its page retry without focus); viser alone does neither.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests import rig

CHAOS = [sys.executable, "-m", "piece.cli", "chaos"]
FAULTS = ["worker-sigkill", "router-restart", "link-cut", "browser-frozen", "tab-unfocused", "sync-worker-killed"]


@pytest.fixture(scope="module")
def faults(tmp_path_factory) -> dict[str, dict]:
    out = tmp_path_factory.mktemp("chaos") / "chaos.json"
    done = subprocess.run([*CHAOS, "--quick", "--kites", "6", "--json", str(out)], cwd=rig.ROOT,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    report = json.loads(out.read_text())
    assert [f["fault"] for f in report["faults"]] == FAULTS
    for f in report["faults"]:
        assert {"fault", "recovered", "recovery_s"} <= set(f)
        assert "error" not in f, f
    return {f["fault"]: f for f in report["faults"]}


def test_a_killed_worker_leaves_the_viewer_at_once_and_flies_again(faults):
    f = faults["worker-sigkill"]
    assert f["liveliness_lost_s"] <= f["vanished_from_viewer_s"] <= 3.0  # the viewer follows the token
    assert f["frames_again_s"] is not None and f["viewer_draws_all_again_s"] is not None, f
    assert f["recovery_s"] == max(f["frames_again_s"], f["viewer_draws_all_again_s"])
    assert f["recovered"] == (f["vanished_from_viewer_s"] <= 1.0 and f["recovery_s"] <= 5.0)


def test_after_a_router_restart_everyone_reconnects_in_the_stored_wind(faults):
    f = faults["router-restart"]
    assert f["wind_kept"] and f["wind_stored_after"] == f["wind_before"]
    assert all(w == f["wind_before"] for w in f["wind_of_workers_after"].values())
    assert None not in f["workers_frames_again_s"].values() and f["viewer_draws_again_s"] is not None, f
    assert f["recovered"] == (f["recovery_s"] <= 5.0)


def test_a_10_s_cut_heals_by_itself(faults):
    f = faults["link-cut"]
    assert f["recovered"], f
    assert f["cut_s"] >= 10.0 and f["wind_kept"]


def test_a_frozen_browser_is_dropped_within_30_s_and_the_viewer_memory_stays_flat(faults):
    f = faults["browser-frozen"]
    assert f["chromium_processes_stopped"] > 0 and len(f["viewer_rss_mb_every_5s"]) >= 2
    assert f["dropped_s"] is not None, f  # within the watch (35 s)
    assert f["viewer_rss_growth_fraction"] <= 0.10
    assert f["recovered"] == (f["dropped_s"] <= 30.0)
    assert f["other_client_still_drawn"]  # one frozen client does not stall the others


def test_an_unfocused_tab_comes_back_after_a_viewer_restart(faults):
    f = faults["tab-unfocused"]
    assert f["page_had_focus"] is False  # the browser's own answer
    assert f["watcher_reconnected"]
    # Within a minute; the floor is 30 s (a focused page took 1 s on a quiet machine, but a SwiftShader
    # page's script stalls for up to 30 s when the machine is loaded), which ``recovered`` says.
    assert f["page_connected_again_s"] is not None, f
    assert f["recovered"] == (f["page_connected_again_s"] <= 30.0)


def test_a_killed_sync_worker_leaves_its_group_and_the_other_flies_on(faults):
    f = faults["sync-worker-killed"]  # on a piece of its own: scenes/crossing.toml, mode "sync"
    assert {f["killed"], f["survivor"]} == {"east", "west"}
    assert f["survivor_left_group_s"] is not None, f  # it forgot the killed worker and waits for nobody
    assert f["recovery_s"] == f["longest_stall_s"] < 3.0  # its frames went on
    assert f["recovered"] == (f["longest_stall_s"] <= 1.1)
