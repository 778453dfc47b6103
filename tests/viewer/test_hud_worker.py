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
