"""A worker's kites sleep in still air and wake in the frame a wind change or a grab reaches them:
real router, worker and client, frames and status as a display sees them."""

from __future__ import annotations

import time

import numpy as np
import pytest

from kite import codec, keys
from tests import rig
from tests.sim.workers import Watch, start_worker

# A small flap: its head's two columns pinned, the last one free, held nearly flat by its bend
# springs; released at rest in still air it is asleep a little over a second later
# (kite.sleep.SETTLE_S), and an 8 m/s updraught lifts its free edge 5 cm in a frame.
STILL = """[scene]
name = "still"

[wind]
velocity = [0.0, 0.0, 0.0]

[kite]
rows = 2
cols = 3
width_m = 0.3
length_m = 0.3
pinned = [[0, 0], [0, 1], [1, 0], [1, 1]]

[[kites]]
name = "flap"
head = [0.0, 0.0, 2.5]
"""
KITE = "flap"


@pytest.fixture
def still(tmp_path):
    scene = tmp_path / "still.toml"
    scene.write_text(STILL)
    with rig.router_running(tmp_path) as router:
        worker = start_worker(tmp_path, router.endpoint, "still", scene)
        try:
            with Watch(router.endpoint, "still") as watch:
                yield watch
        finally:
            assert rig.stop(worker.proc) == 0, worker.output()
            assert "Traceback" not in worker.err.read_text(), worker.output()


def test_a_kite_asleep_in_still_air_moves_in_the_first_frame_of_a_new_wind(still):
    watch = still
    asleep = watch.wait_status(lambda s: s.kites_asleep == 1, 15.0)
    assert asleep.wind == (0.0, 0.0, 0.0)
    resting = watch.wait_frame(KITE)
    later = watch.wait_frame(KITE, lambda f: f.t_sim > resting.t_sim + 0.3)
    np.testing.assert_array_equal(later.positions, resting.positions)  # asleep: not a millimetre
    stamp = time.time()
    watch.session.put(keys.WIND, codec.encode_wind((0.0, 0.0, 8.0), "test", stamp))
    first = watch.wait_frame(KITE, lambda f: f.wind_time == stamp)
    assert np.abs(first.positions - resting.positions).max() > 0.01  # m: measured 5 cm
    status = watch.wait_status(lambda s: s.wind == (0.0, 0.0, 8.0))
    assert status.kites_asleep == 0


def test_a_grab_wakes_a_sleeping_kite_and_its_frames_follow_the_head(still):
    watch = still
    watch.wait_status(lambda s: s.kites_asleep == 1, 15.0)
    resting = watch.wait_frame(KITE)
    watch.session.put(keys.anchor("still", KITE), codec.encode_anchor((0.0, 0.5, 2.5)))
    moved = watch.wait_frame(KITE, lambda f: np.abs(f.positions - resting.positions).max() > 0.4)
    assert moved.positions[:, 1].mean() == pytest.approx(0.5, abs=0.01)  # the head and the flap, 0.5 m over
    # Held still at its new place, it settles and sleeps again.
    again = watch.wait_status(lambda s: s.kites_asleep == 1 and s.anchors == 1, 15.0)
    assert again.kites_asleep == 1
