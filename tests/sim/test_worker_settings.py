"""`kites sim` takes its Zenoh settings from --cfg: a worker whose --cfg names the router's endpoint waits for that
router (not its --connect), says so once, and flies once the router appears."""

from __future__ import annotations

import time

from tests import rig
from tests.sim.test_worker import one_kite_scene
from tests.sim.workers import Watch, start_worker, wait_ready


def test_a_worker_reaches_the_router_its_cfg_names_and_waits_for_it(tmp_path):
    port = rig.free_port()
    endpoint, elsewhere = rig.endpoint_at(port), rig.endpoint_at(rig.free_port())
    cfg = f'connect/endpoints:["{endpoint}"]'
    worker = start_worker(tmp_path, elsewhere, "w-cfg", one_kite_scene(tmp_path, "cfg-kite"), "--cfg", cfg, wait=False)
    router = None
    try:
        said = f"no router at {endpoint} yet"
        rig.wait_until(lambda: said in worker.err.read_text() or worker.proc.poll() is not None, 90)
        assert worker.proc.poll() is None, worker.output()
        router = rig.start_router(tmp_path, port=port)
        wait_ready(worker)
        assert f"fps via {endpoint}, wind" in worker.out.read_text(), worker.output()  # where it is, not --connect
        with Watch(endpoint, "w-cfg") as watch:
            watch.wait_frame("cfg-kite")
        time.sleep(0.2)
        assert worker.err.read_text().count("no router at") == 1, worker.output()  # warned once
    finally:
        assert rig.stop(worker.proc) == 0, worker.output()
        if router is not None:
            rig.stop(router.proc)
