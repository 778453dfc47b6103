"""A worker's fleet on the sea: the waves' clock is the wall clock's, and a free kite cannot be grabbed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from kite import codec
from kite.codec import Rejected
from kite.scene import load_scene
from sim.fleet import Fleet
from tests.rig import ROOT

SEA = ROOT / "scenes" / "sea-tails.toml"


def test_every_flock_rides_waves_on_the_wall_clock():
    before = time.time()
    fleet = Fleet(load_scene(SEA))
    assert before <= fleet.wave_epoch <= time.time()
    assert {b.flock.wave_epoch for b in fleet.batches} == {fleet.wave_epoch}
    assert all(b.flock.water == fleet.scene.water for b in fleet.batches)


def test_a_kite_that_floats_free_refuses_a_grab_and_a_moored_one_obeys():
    fleet = Fleet(load_scene(SEA))
    with pytest.raises(Rejected) as caught:
        fleet.move_head(fleet.kites["drift-1"], codec.Anchor((0.0, 0.0, 1.0), None, "test", 0.0))
    assert caught.value.reason == "free-kite" and "drift-1" in str(caught.value)
    moored = fleet.kites["moored-1"]
    fleet.move_head(moored, codec.Anchor((-1.0, -1.5, 1.5), None, "test", 0.0))
    fleet.sim_time = 0.1
    fleet.step()
    flock = moored.batch.flock
    k = moored.batch.names.index("moored-1")
    assert np.allclose(flock.x[k, flock.topology.pinned].mean(axis=0), (-1.0, -1.5, 1.5), atol=1e-3)
