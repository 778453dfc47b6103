"""Kites of two workers touch (sim/contacts.py): a real router, two `kites sim` processes, their status
and frames as a display sees them. In async each touches the other's kites as received; in sync
the two step in lockstep while near, and when one is killed the other flies on within a second."""

from __future__ import annotations

import time

import numpy as np
import pytest

from kite import codec, keys
from tests import rig
from tests.sim.workers import Watch, start_worker

# Two small sheets, one a worker: "low" held flat at its four corners 5 cm under "high", whose
# head edge is pinned and whose far end an updraught holds up until the test stills the air: then
# it falls onto "low". Without contacts between the workers it falls through to the floor; with
# them it stays on "low".
PAIR = """[scene]
name = "pair"

[wind]
velocity = [0.0, 0.0, 4.0]

[kite]
rows = 3
cols = 5
width_m = 0.4
length_m = 0.8

[[planes]]
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]

[collisions]
mode = "{mode}"

[[kites]]
name = "low"
site = "Low"
head = [-0.1, 0.0, 1.0]
length_m = 1.0
width_m = 0.6
pinned = [[0, 0], [2, 0], [0, 4], [2, 4]]

[[kites]]
name = "high"
site = "High"
head = [0.0, 0.0, 1.05]
length_m = 0.7
pinned = "head_edge"
"""


def _workers(tmp_path, router, mode: str):
    scene = tmp_path / "pair.toml"
    scene.write_text(PAIR.format(mode=mode))
    low = start_worker(tmp_path, router.endpoint, "low", scene, "--kites-of", "Low")
    high = start_worker(tmp_path, router.endpoint, "high", scene, "--kites-of", "High")
    return low, high


def _still_the_air(watch: Watch) -> None:
    """Once both workers send each other their kites: the wind to zero, the free end falls."""
    watch.wait_status(lambda s: s.remote_kites >= 1, 30.0)
    watch.session.put(keys.WIND, codec.encode_wind((0.0, 0.0, 0.0), "test", time.time()))
    watch.wait_status(lambda s: s.wind == (0.0, 0.0, 0.0), 10.0)
    time.sleep(3.0)  # falls, settles


def _tip_height(watch: Watch) -> float:
    """The lowest point of "high"'s free end (its last column), m."""
    frame = watch.wait_frame("high", timeout=10.0)
    cols = 5
    return float(frame.positions[cols - 1 :: cols, 2].min())


@pytest.mark.parametrize("mode", ["async", "sync"])
def test_a_kite_rests_on_another_workers_kite(tmp_path, mode):
    with rig.router_running(tmp_path) as router:
        low, high = _workers(tmp_path, router, mode)
        try:
            with Watch(router.endpoint, "high") as watch:
                _still_the_air(watch)
                status = watch.wait_status(lambda s: True, 5.0)
                assert status.collisions == mode and status.remote_kites >= 1
                tip = _tip_height(watch)
                # On the other sheet (which sags a little under it in sync, where contacts push both).
                assert tip > 0.9, f"the free end went through the other worker's kite: {tip:.3f} m"
                if mode == "sync":
                    assert status.lockstep_group == ("low",)
        finally:
            for w in (high, low):
                assert rig.stop(w.proc) == 0, w.output()
                assert "Traceback" not in w.err.read_text(), w.output()


def test_without_contacts_between_workers_it_falls_through(tmp_path):
    with rig.router_running(tmp_path) as router:
        low, high = _workers(tmp_path, router, "off")
        try:
            with Watch(router.endpoint, "high") as watch:
                watch.session.put(keys.WIND, codec.encode_wind((0.0, 0.0, 0.0), "test", time.time()))
                watch.wait_status(lambda s: s.wind == (0.0, 0.0, 0.0), 30.0)
                time.sleep(3.0)
                assert _tip_height(watch) < 0.9  # through "low" (at 1 m), hanging from its head
        finally:
            for w in (high, low):
                assert rig.stop(w.proc) == 0, w.output()


def test_a_sync_worker_flies_on_within_a_second_when_its_group_is_killed(tmp_path):
    with rig.router_running(tmp_path) as router:
        low, high = _workers(tmp_path, router, "sync")
        try:
            with Watch(router.endpoint, "high") as watch:
                watch.wait_status(lambda s: s.lockstep_group == ("low",), 30.0)
                low.proc.kill()
                low.proc.wait(10)
                killed = time.monotonic()
                before = watch.wait_frame("high", timeout=5.0)
                # Frames go on: within 1 s of the kill, and in real time again after it.
                later = watch.wait_frame("high", lambda f: f.t_sim > before.t_sim + 0.5, timeout=5.0)
                assert time.monotonic() - killed < 1.0 + 0.5 + 1.0
                status = watch.wait_status(lambda s: s.peers_left >= 1, 5.0)
                assert status.lockstep_group == () and status.remote_kites == 0
                assert np.isfinite(later.positions).all()
        finally:
            assert rig.stop(high.proc) == 0, high.output()
            rig.stop(low.proc)
