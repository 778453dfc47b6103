"""The HUD's worker line: what a technician reads of a worker's status."""

from __future__ import annotations

import dataclasses

from tests.fuzz.payloads import STATUS
from viewer.hud import Hud
from viewer.link import EMPTY


def test_the_worker_line_says_how_many_kites_sleep_and_nothing_when_none_do():
    awake = Hud._worker_text("w", [], EMPTY, STATUS)
    assert "x real time" in awake and "asleep" not in awake
    asleep = Hud._worker_text("w", [], EMPTY, dataclasses.replace(STATUS, kites_asleep=7))
    assert "1.00x real time · 7 asleep" in asleep


def test_the_worker_line_says_how_its_kites_touch_other_workers_and_whom_it_waits_for():
    plain = Hud._worker_text("w", [], EMPTY, STATUS)
    assert "touching" not in plain and "lockstep" not in plain
    within = Hud._worker_text("w", [], EMPTY, dataclasses.replace(STATUS, collisions="within", contacts_per_s=1234.0))
    assert "touching: 1,234 contacts/s" in within and "other workers" not in within
    sync = dataclasses.replace(STATUS, collisions="sync", remote_kites=3, remote_penetrating=0.02,
                               lockstep_group=("east",), lockstep_wait_ms=12.5)  # fmt: skip
    line = Hud._worker_text("w", [], EMPTY, sync)
    assert "sync: 3 kites of other workers near, 2 % of frames inside them" in line
    assert "in lockstep with east, waiting 12.5 ms a frame" in line
