"""`kites netlab`: real namespaces, links, router and workers (root only), and its link syntax."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

import fabric
from deploy import netlab
from kite import codec, keys
from tests.rig import ROOT, wait_until

NETLAB = (sys.executable, "-m", "piece.cli", "netlab")


def test_a_link_is_parsed_from_its_settings_on_top_of_the_preset():
    base = {s: netlab.Link(s, **v) for s, v in netlab.PRESETS["igrid2002"].items()}
    link = netlab.parse_link("Tokyo:delay=0.2s,loss=2%", base)
    assert link == netlab.Link("Tokyo", delay_ms=200.0, loss=0.02, rate_mbit=10.0)
    assert netlab.parse_link("Lab:rate=500kbit").rate_mbit == 0.5
    for bad in ("Tokyo", "Tokyo:delay=fast", "Tokyo:loss=150%", "Tokyo:jitter=1ms"):
        with pytest.raises(netlab.BadLink):
            netlab.parse_link(bad)


# Runs the command with NetfilterQueue unimportable, as on a machine set up by `./kites up` alone.
WITHOUT_NETFILTERQUEUE = (
    "import sys; sys.modules['netfilterqueue'] = None; from piece.cli import main; sys.exit(main())"
)


@pytest.mark.parametrize("argv", [["netlab", "--preset", "igrid2002"], ["netlab", "--link", "Tokyo:delay=1ms"]])
def test_without_netfilterqueue_netlab_says_what_to_install_in_one_line(argv):
    done = subprocess.run([sys.executable, "-c", WITHOUT_NETFILTERQUEUE, *argv], cwd=ROOT, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert done.stderr == (
        "kites netlab: needs the netfilterqueue package for its packet delay: "
        "pip install 'kites[netlab]' (it builds against Debian's libnetfilter-queue-dev)\n"
    )
    assert done.stdout == ""


def test_without_netfilterqueue_the_delay_process_says_what_to_install_in_one_line(tmp_path):
    code = WITHOUT_NETFILTERQUEUE.replace("from piece.cli import main", "from deploy.delay import main")
    done = subprocess.run([sys.executable, "-c", code, "--queue", "1", "--control", str(tmp_path / "delay-1.json")],
                          cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("kites delay: needs the netfilterqueue package for its packet delay: pip install")
    assert len(done.stderr.splitlines()) == 1


class _Frames:
    """Frames seen from the root namespace, per worker: (seq, kite, latency ms)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.seen: dict[str, list[tuple[int, str, float]]] = {}

    def __call__(self, sample) -> None:
        worker, kite = keys.parse_frame(str(sample.key_expr))
        head = codec.decode_frame_header(sample.payload.to_bytes())
        with self.lock:
            self.seen.setdefault(worker, []).append((head.seq, kite, 1e3 * (time.time() - head.t_send)))

    def workers(self) -> set[str]:
        with self.lock:
            return set(self.seen)

    def take(self) -> dict[str, list[tuple[int, str, float]]]:
        with self.lock:
            out, self.seen = self.seen, {}
        return out


def _loss_and_latency(frames: list[tuple[int, str, float]]) -> tuple[float, float]:
    by_kite: dict[str, set[int]] = {}
    for seq, kite, _ in frames:
        by_kite.setdefault(kite, set()).add(seq)
    expected = sum(max(s) - min(s) + 1 for s in by_kite.values())
    latencies = sorted(lat for _, _, lat in frames)
    return 1 - sum(map(len, by_kite.values())) / expected, latencies[len(latencies) // 2]


@pytest.mark.skipif(sys.platform != "linux", reason="network namespaces are Linux")
def test_a_lab_of_two_sites_delays_drops_and_changes_its_links_and_leaves_nothing(tmp_path):
    if os.geteuid() != 0:
        pytest.fail("test_netlab needs root: it builds network namespaces, veths, iptables rules and tc qdiscs")
    out = open(tmp_path / "netlab.out", "w+")
    lab = subprocess.Popen(
        [*NETLAB, "--link", "Chicago:delay=20ms,loss=10%", "--link", "Tokyo:delay=120ms,rate=20mbit",
         "--no-viewer", "--exit-after", "60", "--state-dir", str(tmp_path / "state")],
        cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        wait_until(lambda: "kites netlab: running" in (tmp_path / "netlab.out").read_text() or lab.poll(), 150, 0.2)
        text = (tmp_path / "netlab.out").read_text()
        assert "kites netlab: running" in text, text
        assert "delay by nfqueue" in text or "delay by netem" in text
        frames = _Frames()
        with fabric.open_session("client", connect=["tcp/10.77.0.2:7447"]) as session:
            subscriber = session.declare_subscriber(keys.FRAMES_ALL, frames)
            try:
                # Both sites' frames reach this subscriber (a fresh subscription crosses the lossy
                # link in its own time: once, a full-suite run saw none of chicago's in 5 s),
                # then a fresh 5 s window is measured.
                try:
                    wait_until(lambda: frames.workers() == {"chicago", "tokyo"}, 30, 0.2)
                except TimeoutError:  # say which site stayed silent, and what it and the lab printed
                    silent = sorted({"chicago", "tokyo"} - frames.workers())
                    logs = "".join(
                        f"\n{w}.log:\n{(tmp_path / 'state' / 'logs' / f'{w}.log').read_text()[-2000:]}" for w in silent
                    )
                    lab_said = (tmp_path / "netlab.out").read_text()
                    pytest.fail(f"in 30 s no frame came from {silent}; the lab said:\n{lab_said}{logs}")
                frames.take()
                time.sleep(5)
                seen = frames.take()
                assert set(seen) == {"chicago", "tokyo"}, seen.keys()
                chicago_loss, chicago_ms = _loss_and_latency(seen["chicago"])
                tokyo_loss, tokyo_ms = _loss_and_latency(seen["tokyo"])
                assert 0.05 < chicago_loss < 0.16, chicago_loss  # 10% of the frames: seq gaps
                assert tokyo_loss < 0.02, tokyo_loss
                assert abs(chicago_ms - 20) < 6 and abs(tokyo_ms - 120) < 24, (chicago_ms, tokyo_ms)
                change = [*NETLAB, "--set", "Chicago:delay=150ms,loss=0%", "--state-dir", str(tmp_path / "state")]
                done = subprocess.run(change, cwd=ROOT, capture_output=True, text=True, timeout=30)
                assert done.returncode == 0, done.stderr
                time.sleep(2)
                frames.take()
                time.sleep(3)
                chicago_loss, chicago_ms = _loss_and_latency(frames.take()["chicago"])
                assert abs(chicago_ms - 150) < 30 and chicago_loss < 0.02, (chicago_ms, chicago_loss)
            finally:
                subscriber.undeclare()
        lab.send_signal(signal.SIGINT)  # as Ctrl-C
        assert lab.wait(30) == 0
    finally:
        if lab.poll() is None:
            lab.kill()
            lab.wait(10)
        out.close()
        subprocess.run([*NETLAB, "--clean"], cwd=ROOT, capture_output=True, timeout=60)
    assert "kites netlab: removed the lab" in (tmp_path / "netlab.out").read_text()
    assert netlab.namespaces() == []


@pytest.mark.skipif(sys.platform != "linux", reason="network namespaces are Linux")
def test_clean_removes_what_a_killed_lab_left():
    if os.geteuid() != 0:
        pytest.fail("test_netlab needs root: it builds network namespaces")
    subprocess.run(["ip", "netns", "add", "kites-leftover"], check=True, timeout=10)
    try:
        done = subprocess.run([*NETLAB, "--clean"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0 and "kites-leftover" in done.stdout, done
        assert "kites-leftover" not in netlab.namespaces()
    finally:
        subprocess.run(["ip", "netns", "delete", "kites-leftover"], capture_output=True, timeout=10)


@pytest.mark.skipif(sys.platform != "linux", reason="network namespaces are Linux")
def test_the_igrid_preset_meets_its_links_and_a_rate_cap_below_the_stream_lowers_the_fps(tmp_path):
    if os.geteuid() != 0:
        pytest.fail("kites netlab needs root (network namespaces, iptables, tc): run the tests as root")
    # Three 5 x 50 kites at 60 fps need about 1.3 Mbit/s; Tokyo gets 0.5.
    report = tmp_path / "lab.json"
    lab = subprocess.run([*NETLAB, "--preset", "igrid2002", "--link", "Tokyo:rate=0.5mbit", "--no-viewer",
                          "--state-dir", str(tmp_path / "state"), "--exit-after", "15", "--json", str(report)],
                         cwd=ROOT, capture_output=True, text=True, timeout=180)  # fmt: skip
    assert lab.returncode == 0, lab.stdout[-2000:] + lab.stderr[-2000:]
    sites = {s["site"]: s for s in json.loads(report.read_text())["sites"]}
    assert set(sites) == {"Chicago", "Vancouver", "Tokyo", "Virginia"}
    for name in ("Chicago", "Vancouver", "Virginia"):
        s = sites[name]
        assert abs(s["measured_latency_ms"] - s["delay_ms"]) <= max(0.2 * s["delay_ms"], 5.0), s
        assert abs(s["measured_loss"] - s["loss"]) <= 0.02, s
        assert s["measured_fps"] > 50, s
    assert sites["Tokyo"]["measured_fps"] < 0.5 * min(sites[n]["measured_fps"] for n in ("Chicago", "Virginia"))
    assert not [n for n in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
                if n.startswith("kites-")]  # fmt: skip
