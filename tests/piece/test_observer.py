"""piece.live.Observer reading viewers' status through a real router: the kites a viewer says it
draws, when that count changed, a stopped viewer's final word and a killed viewer's stale one."""

from __future__ import annotations

import dataclasses
import time

from kite import codec, keys
from piece import live
from piece.live import Observer
from tests import rig
from tests.fuzz.payloads import DISPLAY_STATUS


def put(session, viewer: str, **changes) -> None:
    status = dataclasses.replace(DISPLAY_STATUS, viewer=viewer, t_send=time.time(), **changes)
    session.put(keys.display_status(viewer), codec.encode_display_status(status))


def test_the_observer_reads_what_the_viewer_says_it_draws(router):
    with rig.client(router.endpoint) as session, Observer(router.endpoint) as seen:
        t0 = time.monotonic()
        rig.wait_until(lambda: put(session, "v1", kites=6) or seen.kites_drawn() == 6, 10.0)
        assert seen.viewer_status().viewer == "v1" and seen.drawn_at_least(6, t0) is not None
        t1 = time.monotonic()
        put(session, "v1", kites=6)  # the same count again is no change
        put(session, "v1", kites=4)
        rig.wait_until(lambda: seen.kites_drawn() == 4, 5.0)
        assert seen.drawn_at_most(4, t1) is not None and seen.drawn_at_least(5, t1) is None
        assert seen.kites_drawn(since=time.monotonic()) is None  # nothing has arrived since now
        put(session, "v1", kites=4, final=True)  # a viewer that stopped draws nothing
        rig.wait_until(lambda: seen.kites_drawn() == 0, 5.0)
        assert [kites for _, viewer, kites in seen.drawn] == [6, 4, 0]
        put(session, "v2", kites=6)  # its successor (a restarted viewer has a new name)
        rig.wait_until(lambda: seen.kites_drawn() == 6 and seen.viewer_status().viewer == "v2", 5.0)
        session.put(keys.display_status("v3"), b"\x00not a status")
        rig.wait_until(lambda: seen.rejected, 5.0)
        assert all(reason.startswith("display status: ") for reason in seen.rejected), seen.rejected
        time.sleep(live.VIEWER_STALE_S + 0.2)  # a viewer that was killed says nothing more
        assert seen.viewer_status() is None and seen.kites_drawn() is None
