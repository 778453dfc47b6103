"""`kites netlab`: the 2002 network on one machine: a network namespace per site and one for the display.

    kites netlab --preset igrid2002                       # four sites, delays to Amsterdam
    kites netlab --link Tokyo:delay=200ms,loss=2%,rate=5mbit
    kites netlab --set Tokyo:delay=300ms                  # change a link of the running lab
    kites netlab --clean                                  # remove whatever kites-* was left over

Linux, as root. The hosts are namespaces (``kites-<site>``, ``kites-display``) linked as a
star: a veth pair from each site to the display, 10.77.<i>.0/30 (.1 the display, .2 the site),
and one from the machine's own namespace to the display, 10.77.0.0/30 (.1 here, .2 the
display), which is how the viewer (run here, on 127.0.0.1) reaches the router. Those
addresses exist only on links this lab creates and removes.

The router runs in ``kites-display`` listening on TCP and UDP 7447 (two links a session) and
QUIC-over-UDP 7449; each site's worker runs in its namespace and connects over ``--transport``
(``TRANSPORTS``; default udp: frames over UDP, like the original's segments, a lost datagram a
lost frame where TCP would resend it late, and declarations, queries and status over TCP, which
resends them: ``fabric.split_link``).

``--trials N --json PATH`` starts N labs in a row and times, from each lab's start (every
process ready), how soon the viewer draws every site's kites and a fresh subscriber has each
site's frames (docs/bench/netlab-loss.json).

Each link's impairments, applied in both directions, on the receiving side (impairing a
sender's OUTPUT throttles TCP and breaks zenoh's UDP link):

- **delay**: netem if the kernel has it; otherwise (this machine) an iptables NFQUEUE rule on
  INPUT and a ``deploy.delay`` process per queue that holds each packet for the delay.
- **loss**: iptables ``-m statistic --mode random --probability P -j DROP`` on INPUT.
- **rate**: ``tc qdisc replace ... root tbf`` on each end's egress.

Links can be changed while the lab runs: ``--set`` writes the lab's links file
(``STATE_DIR/links.json``), which the lab re-reads every ``WATCH`` s. Everything is removed on
exit, also after Ctrl-C, SIGTERM or a crash of a child (``finally``); after a SIGKILL of the
lab itself, ``--clean`` removes every namespace named ``kites-*`` and what runs in it.

The lab measures what the display receives with a probe in this namespace (a zenoh client
on the root link, subscribed to every frame): per site the latency (arrival minus the
frame's ``t_send``: the namespaces share one clock), loss (sequence gaps) and frames/s.
``--zenoh-config FILE`` and ``--cfg KEY:VALUE`` go to the router, every worker, the viewer and the probe.
``--exit-after S --json PATH`` writes them against the configured links:
``{"sites": [{"site", "delay_ms", "loss", "rate_mbit", "measured_latency_ms", "measured_loss",
"measured_fps"}], "delay_mechanism"}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import fabric
from deploy.delay import NEEDS, netfilterqueue_missing
from kite import keys

PREFIX = "kites-"
DISPLAY = "kites-display"
ROOT_LINK = "kites-v0"  # the veth end in the machine's own namespace
NET = "10.77"
PORT = 7447
QUIC_PORT = 7449  # the router's QUIC-over-UDP listener (--transport quic-udp); UDP 7447 is zenoh's own UDP
STATE_DIR = Path("/run/kites-netlab")
WATCH = 0.5  # s between looks at the links file
TRIAL_FLOOR = 5.0  # s: every site's kites on the display within this of the lab's start (issue 17)
TRIAL_WAIT = 30.0  # s a trial waits for a site before calling it silent
READY_TIMEOUT = 120.0  # s: a worker's first start may compile the numba kernels
STOP_TIMEOUT = 5.0  # s each process gets to stop before it is killed
RATE_LATENCY_MS = 50  # tbf: how long a packet may wait for tokens before it is dropped

# One-way delays to Amsterdam (about half the round trips of 2002's research networks), small loss, 2002-ish rates.
PRESETS = {
    "igrid2002": {
        "Chicago": {"delay_ms": 50.0, "loss": 0.001, "rate_mbit": 100.0},
        "Vancouver": {"delay_ms": 75.0, "loss": 0.002, "rate_mbit": 45.0},
        "Tokyo": {"delay_ms": 130.0, "loss": 0.01, "rate_mbit": 10.0},
        "Virginia": {"delay_ms": 45.0, "loss": 0.001, "rate_mbit": 100.0},
    }
}


def _worker_link(transport: str, host: str) -> list[str]:
    """The flags of a worker reaching the router at ``host`` over ``transport`` (see TRANSPORTS)."""
    if transport == "udp":
        return [w for key, value in fabric.split_link(f"{host}:{PORT}") for w in ("--cfg", f"{key}:{value}")]
    if transport == "quic-udp":
        return ["--connect", f"udp/{host}:{QUIC_PORT}?rel=1;mixed_rel=1"]
    return ["--connect", f"{'udp' if transport == 'udp-only' else 'tcp'}/{host}:{PORT}"]


# --transport: how a worker reaches the router (deploy/README.md, "Lossy links", measures them at 20% loss).
# udp: one session of two links, TCP for declarations, queries and status, UDP for the frames (fabric.split_link);
# tcp: one TCP link; udp-only: one UDP link, where zenoh resends nothing, so a lost declaration can leave a
# site silent for good; quic-udp: one QUIC link over UDP without TLS (`?rel=1;mixed_rel=1`), reliable
# streams and best-effort datagrams, but the datagrams are under QUIC's congestion control.
TRANSPORTS = ("udp", "tcp", "udp-only", "quic-udp")


@dataclass(frozen=True)
class Link:
    """One site's link to the display: one-way delay (ms), loss (fraction 0..1), rate (Mbit/s, 0: unlimited)."""

    site: str
    delay_ms: float = 0.0
    loss: float = 0.0
    rate_mbit: float = 0.0


class BadLink(ValueError):
    pass


_UNITS = {
    "delay": {"ms": 1.0, "s": 1e3, "us": 1e-3, "": 1.0},
    "rate": {"kbit": 1e-3, "mbit": 1.0, "gbit": 1e3, "": 1.0},
}


def parse_link(text: str, base: dict[str, Link] | None = None) -> Link:
    """``SITE:delay=50ms,loss=1%,rate=10mbit`` (each setting optional) on top of ``base[SITE]``."""
    site, sep, settings = text.partition(":")
    site = site.strip()
    if not site or not sep:
        raise BadLink(f"--link {text!r}: expected SITE:delay=..,loss=..,rate=..")
    link = (base or {}).get(site, Link(site))
    for item in filter(None, (s.strip() for s in settings.split(","))):
        name, _, value = item.partition("=")
        m = re.fullmatch(r"([0-9.]+)\s*([a-z%]*)", value.strip().lower())
        if m is None:
            raise BadLink(f"--link {site}: {name}={value!r} is not a number with a unit")
        number, unit = float(m.group(1)), m.group(2)
        if name == "delay" and unit in _UNITS["delay"] and number * _UNITS["delay"][unit] <= 10_000:
            link = dataclasses.replace(link, delay_ms=number * _UNITS["delay"][unit])
        elif name == "loss" and unit in ("%", "") and (number / 100 if unit == "%" else number) <= 1:
            link = dataclasses.replace(link, loss=number / 100 if unit == "%" else number)
        elif name == "rate" and unit in _UNITS["rate"] and 0 <= number * _UNITS["rate"][unit] <= 10_000:
            link = dataclasses.replace(link, rate_mbit=number * _UNITS["rate"][unit])
        else:
            raise BadLink(
                f"--link {site}: {item!r}: allowed delay=0..10000ms|s|us, loss=0..100% (or 0..1), rate=kbit|mbit|gbit"
            )
    return link


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=sorted(PRESETS), help="links of a known network (igrid2002)")
    parser.add_argument("--link", action="append", default=[], metavar="SITE:SETTINGS",
                        help="a site's link, e.g. Tokyo:delay=130ms,loss=1%%,rate=10mbit (repeatable)")  # fmt: skip
    parser.add_argument("--set", action="append", default=[], metavar="SITE:SETTINGS",
                        help="change links of the running lab and exit")  # fmt: skip
    parser.add_argument("--clean", action="store_true", help="remove every kites-* namespace and its processes")
    parser.add_argument(
        "--scene", type=Path, default=fabric.DEFAULT_SCENE, metavar="FILE", help="scene (default igrid2002)"
    )
    parser.add_argument("--transport", choices=sorted(TRANSPORTS), default="udp",
                        help="workers' link to the router: udp (frames over UDP, the rest over TCP), tcp, udp-only "
                             "(one UDP link: a lost declaration stays lost), quic-udp (QUIC over UDP, datagrams "
                             "for frames)")  # fmt: skip
    parser.add_argument("--segments", type=int, metavar="N", help="workers send each frame as N segments")
    parser.add_argument("--no-viewer", action="store_true", help="do not start the viewer")
    parser.add_argument("--port", type=int, default=8080, help="the viewer's web port on 127.0.0.1 (default 8080)")
    parser.add_argument("--state-dir", type=Path, default=STATE_DIR, help=f"control files (default {STATE_DIR})")
    parser.add_argument("--exit-after", type=float, metavar="SECONDS", help="stop cleanly after this long")
    parser.add_argument("--json", type=Path, metavar="PATH", help="with --exit-after: configured against measured")
    parser.add_argument("--trials", type=int, metavar="N",
                        help=f"with --json: start N labs in a row, timing how soon every site's kites reach "
                             f"the display (the viewer's status) and a fresh subscriber; ok if all within "
                             f"{TRIAL_FLOOR:g} s")  # fmt: skip
    fabric.add_zenoh_arguments(parser)


# -- commands --------------------------------------------------------------------------------------


def sh(*argv: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    """Run one command (in namespace ``ns``); CalledProcessError names the command and its stderr."""
    full = (["ip", "netns", "exec", ns] if ns else []) + list(argv)
    done = subprocess.run(full, capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(full)}: exit {done.returncode}: {done.stderr.strip()}")
    return done


def namespaces() -> list[str]:
    out = sh("ip", "netns", "list").stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(PREFIX)]


def clean() -> list[str]:
    """Kill what runs in every kites-* namespace, delete them and the root link; the names removed."""
    removed = []
    for ns in namespaces():
        for pid in sh("ip", "netns", "pids", ns, check=False).stdout.split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        sh("ip", "netns", "delete", ns, check=False)
        removed.append(ns)
    if sh("ip", "link", "show", ROOT_LINK, check=False).returncode == 0:
        sh("ip", "link", "delete", ROOT_LINK, check=False)
        removed.append(ROOT_LINK)
    return removed


def has_netem() -> bool:
    """Whether this kernel has netem: try it on a scratch namespace's loopback."""
    ns = f"{PREFIX}probe"
    sh("ip", "netns", "add", ns)
    try:
        return (
            sh("tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms", ns=ns, check=False).returncode == 0
        )
    finally:
        sh("ip", "netns", "delete", ns, check=False)


# -- the lab -----------------------------------------------------------------------------------------


@dataclass
class Site:
    index: int  # 1..: the /30 is NET.<index>.0
    link: Link
    worker: str
    ns: str

    @property
    def display_if(self) -> str:
        return f"vs{self.index}"  # in kites-display

    @property
    def router_addr(self) -> str:
        return f"{NET}.{self.index}.1"


SITE_IF = "vd"  # in each site's namespace


class Lab:
    def __init__(self, links: list[Link], args: argparse.Namespace):
        self.args = args
        self.sites = [Site(i + 1, link, keys.name_for_site(link.site, i), f"{PREFIX}{keys.name_for_site(link.site, i)}")
                      for i, link in enumerate(links)]  # fmt: skip
        self.netem = False
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.startup: dict[str, float] = {}  # process name -> s from its start to its ready line
        self.state = args.state_dir
        self.logs = self.state / "logs"

    @property
    def mechanism(self) -> str:
        return "netem" if self.netem else "nfqueue (deploy.delay, NetfilterQueue) on the receiver's INPUT"

    # building

    def build(self) -> None:
        self.netem = has_netem()
        self.logs.mkdir(parents=True, exist_ok=True)
        sh("ip", "netns", "add", DISPLAY)
        sh("ip", "link", "add", ROOT_LINK, "type", "veth", "peer", "name", "v0", "netns", DISPLAY)
        sh("ip", "addr", "add", f"{NET}.0.1/30", "dev", ROOT_LINK)
        sh("ip", "link", "set", ROOT_LINK, "up")
        for cmd in (("ip", "addr", "add", f"{NET}.0.2/30", "dev", "v0"), ("ip", "link", "set", "v0", "up"),
                    ("ip", "link", "set", "lo", "up")):  # fmt: skip
            sh(*cmd, ns=DISPLAY)
        for site in self.sites:
            sh("ip", "netns", "add", site.ns)
            sh("ip", "link", "add", site.display_if, "netns", DISPLAY, "type", "veth", "peer", "name", SITE_IF,
               "netns", site.ns)  # fmt: skip
            sh("ip", "addr", "add", f"{site.router_addr}/30", "dev", site.display_if, ns=DISPLAY)
            sh("ip", "link", "set", site.display_if, "up", ns=DISPLAY)
            sh("ip", "addr", "add", f"{NET}.{site.index}.2/30", "dev", SITE_IF, ns=site.ns)
            sh("ip", "link", "set", SITE_IF, "up", ns=site.ns)
            sh("ip", "link", "set", "lo", "up", ns=site.ns)
            # Each end's INPUT passes through a chain of its own, so a change flushes and refills just that.
            for ns, dev, chain in self._ends(site):
                sh("iptables", "-N", chain, ns=ns)
                sh("iptables", "-A", "INPUT", "-i", dev, "-j", chain, ns=ns)
            self.shape(site, site.link)
        self.write_links()

    def _ends(self, site: Site) -> list[tuple[str, str, str]]:
        """(namespace, receiving interface, its chain) for both directions of a site's link."""
        return [(DISPLAY, site.display_if, f"kites-{site.index}"), (site.ns, SITE_IF, "kites-in")]

    def _queue(self, site: Site, ns: str) -> int:
        return site.index if ns == DISPLAY else 100 + site.index

    def shape(self, site: Site, link: Link) -> None:
        """Apply ``link`` to both ends of ``site``'s veth pair (replacing what was there)."""
        for ns, _dev, chain in self._ends(site):
            sh("iptables", "-F", chain, ns=ns)
            if link.loss > 0:
                sh("iptables", "-A", chain, "-m", "statistic", "--mode", "random", "--probability",
                   f"{link.loss:.6f}", "-j", "DROP", ns=ns)  # fmt: skip
            egress = SITE_IF if ns == DISPLAY else site.display_if  # the other end sends into this one
            egress_ns = site.ns if ns == DISPLAY else DISPLAY
            if self.netem:
                qdisc = ["netem", "delay", f"{link.delay_ms}ms"]
                if link.rate_mbit > 0:
                    qdisc += ["rate", f"{link.rate_mbit}mbit"]
                sh("tc", "qdisc", "replace", "dev", egress, "root", *qdisc, ns=egress_ns)
                continue
            if link.rate_mbit > 0:
                rate_bps = link.rate_mbit * 1e6
                burst = max(int(rate_bps / 8 / 100), 4000)  # bytes: 10 ms at the rate, at least a few MTUs
                sh("tc", "qdisc", "replace", "dev", egress, "root", "tbf", "rate", f"{link.rate_mbit}mbit",
                   "burst", str(burst), "latency", f"{RATE_LATENCY_MS}ms", ns=egress_ns)  # fmt: skip
            else:
                sh("tc", "qdisc", "del", "dev", egress, "root", ns=egress_ns, check=False)
            queue = self._queue(site, ns)
            control = self.state / f"delay-{queue}.json"
            control.write_text(json.dumps({"delay_ms": link.delay_ms}))
            if link.delay_ms > 0:
                if not any(name == f"delay-{queue}" for name, _ in self.procs):
                    self._spawn(f"delay-{queue}", ns, [sys.executable, "-m", "deploy.delay", "--queue", str(queue),
                                                       "--control", str(control)], "delaying")  # fmt: skip
                sh("iptables", "-A", chain, "-j", "NFQUEUE", "--queue-num", str(queue), ns=ns)
        site.link = link

    def write_links(self) -> None:
        path = self.state / "links.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({s.link.site: dataclasses.asdict(s.link) for s in self.sites}, indent=2))
        tmp.replace(path)
        self._links_mtime = path.stat().st_mtime_ns

    def watch_links(self) -> None:
        """Apply what ``--set`` wrote to the links file since the last look."""
        path = self.state / "links.json"
        try:
            mtime = path.stat().st_mtime_ns
            if mtime == self._links_mtime:
                return
            self._links_mtime = mtime
            wanted = {site: Link(**d) for site, d in json.loads(path.read_text()).items()}
        except (OSError, ValueError, TypeError) as e:
            print(f"kites netlab: ignoring {path}: {e}", file=sys.stderr)
            return
        for site in self.sites:
            link = wanted.get(site.link.site)
            if link is not None and link != site.link:
                self.shape(site, link)
                print(f"kites netlab: {site.link.site} now {describe(link)}", flush=True)

    # processes

    def _spawn(self, name: str, ns: str | None, argv: list[str], ready: str) -> subprocess.Popen:
        """Start ``name`` and wait for its ``ready`` line."""
        proc = self._start(name, ns, argv)
        self._wait_ready([(name, proc, time.monotonic(), ready)])
        return proc

    def _start(self, name: str, ns: str | None, argv: list[str]) -> subprocess.Popen:
        full = (["ip", "netns", "exec", ns] if ns else []) + argv
        out = open(self.logs / f"{name}.log", "w")  # noqa: SIM115 (closed with the lab)
        proc = subprocess.Popen(full, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=fabric.ROOT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"), preexec_fn=fabric.die_with_parent,
                                start_new_session=True)  # fmt: skip
        self.procs.append((name, proc))
        return proc

    def _wait_ready(self, waiting: list[tuple[str, subprocess.Popen, float, str]]) -> None:
        """Wait for each (name, process, its start time, its ready line); its seconds to ready in ``startup``."""
        while waiting:
            for item in list(waiting):
                name, proc, started, ready = item
                log = self.logs / f"{name}.log"
                if ready in log.read_text(errors="replace"):
                    self.startup[name] = time.monotonic() - started
                    waiting.remove(item)
                elif proc.poll() is not None or time.monotonic() > started + READY_TIMEOUT:
                    raise RuntimeError(f"{name} did not start (exit {proc.poll()}): {log.read_text()[-1500:]}")
            time.sleep(0.05)

    def start(self) -> None:
        kites = [sys.executable, "-m", "piece.cli"]
        zenoh_flags = self.args.zenoh_settings.argv()
        listen = [f"tcp/0.0.0.0:{PORT}", f"udp/0.0.0.0:{PORT}", f"udp/0.0.0.0:{QUIC_PORT}?rel=1;mixed_rel=1"]
        split = [w for key, value in fabric.SPLIT_LINK_ROUTER for w in ("--cfg", f"{key}:{value}")]
        self._spawn("router", DISPLAY, kites + ["router", "--listen", *listen, "--state",
                                                 str(self.state / "router.msgpack"), *split, *zenoh_flags],
                    "listening")  # fmt: skip
        workers = []
        for site in self.sites:
            argv = kites + ["sim", *_worker_link(self.args.transport, site.router_addr), "--scene",
                            str(self.args.scene), "--name", site.worker, "--site", site.link.site,
                            "--kites-of", site.link.site, *zenoh_flags]  # fmt: skip
            if self.args.segments:
                argv += ["--segments", str(self.args.segments)]
            # All at once: a lossy link's open takes seconds, and each site's waits beside the others'.
            workers.append((site.worker, self._start(site.worker, site.ns, argv), time.monotonic(), "ready"))
        self._wait_ready(workers)
        if not self.args.no_viewer:
            self._spawn("viewer", None, kites + ["viewer", "--connect", self.viewer_endpoint, "--host", "127.0.0.1",
                                                 "--port", str(self.args.port), *zenoh_flags], "http://")  # fmt: skip

    @property
    def viewer_endpoint(self) -> str:
        return f"tcp/{NET}.0.2:{PORT}"

    def stop(self) -> None:
        for _name, proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for _name, proc in reversed(self.procs):
            try:
                proc.wait(STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(STOP_TIMEOUT)
        self.procs.clear()


def describe(link: Link) -> str:
    rate = f"{link.rate_mbit:g} Mbit/s" if link.rate_mbit else "unlimited"
    return f"delay {link.delay_ms:g} ms, loss {100 * link.loss:g}%, rate {rate}"


# -- measuring what arrives ---------------------------------------------------------------------------


class Probe:
    """Per worker: frame latency (arrival - t_send, ms), sequence gaps and frames/s, from a client on ``endpoint``."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self.lock = threading.Lock()
        self.latency: dict[str, list[float]] = {}
        self.seqs: dict[tuple[str, str], set[int]] = {}
        self.first: dict[str, float] = {}
        self.frames: dict[str, int] = {}

    def on_frame(self, sample) -> None:
        from kite import codec, keys

        now = time.time()
        try:
            worker, kite = keys.parse_frame(str(sample.key_expr))
            head = codec.decode_frame_header(sample.payload.to_bytes())
            seq, t_send = head.seq, head.t_send
        except Exception:  # a probe counts what it can read
            return
        with self.lock:
            self.latency.setdefault(worker, []).append(1e3 * (now - t_send))
            self.seqs.setdefault((worker, kite), set()).add(seq)
            self.first.setdefault(worker, now)
            self.frames[worker] = self.frames.get(worker, 0) + (head.seg == 0)

    def summary(self, worker: str) -> dict:
        with self.lock:
            lat = sorted(self.latency.get(worker, []))
            sets = [s for (w, _), s in self.seqs.items() if w == worker]
            expected = sum(max(s) - min(s) + 1 for s in sets)
            got = sum(len(s) for s in sets)
            span = time.time() - self.first.get(worker, time.time())
            kites = max(len(sets), 1)
            return {
                "measured_latency_ms": lat[len(lat) // 2] if lat else None,
                "measured_loss": (1 - got / expected) if expected else None,
                "measured_fps": self.frames.get(worker, 0) / kites / span if span > 0 else None,
            }


def _links_from(args: argparse.Namespace, scene_sites: list[str]) -> list[Link]:
    base = {site: Link(site, **v) for site, v in PRESETS.get(args.preset or "", {}).items()}
    chosen = dict(base) if args.preset else {}
    for text in args.link:
        link = parse_link(text, base)
        chosen[link.site] = link
        base[link.site] = link
    if not chosen:
        chosen = {site: Link(site) for site in scene_sites}
    unknown = [s for s in chosen if s not in scene_sites]
    if unknown:
        raise BadLink(f"--link: {', '.join(unknown)} not in the scene's sites ({', '.join(scene_sites)})")
    return list(chosen.values())


def _set(args: argparse.Namespace) -> int:
    path = args.state_dir / "links.json"
    try:
        current = {site: Link(**d) for site, d in json.loads(path.read_text()).items()}
    except (OSError, ValueError, TypeError) as e:
        print(f"kites netlab: --set: no running lab ({path}: {e})", file=sys.stderr)
        return 1
    for text in args.set:
        link = parse_link(text, current)
        if link.site not in current:
            print(f"kites netlab: --set: the lab has no site {link.site!r} ({', '.join(current)})", file=sys.stderr)
            return 2
        current[link.site] = link
    tmp = path.with_suffix(".set")
    tmp.write_text(json.dumps({s: dataclasses.asdict(v) for s, v in current.items()}, indent=2))
    tmp.replace(path)
    print(f"kites netlab: asked the lab for {', '.join(args.set)}")
    return 0


def run(args: argparse.Namespace) -> int:
    # Checked before anything is built, or every delay process of the lab dies at its first import. Checked even
    # where netem would delay instead: which one a lab uses is found out only as root, with a probe namespace.
    if not (args.clean or args.set) and netfilterqueue_missing():
        print(f"kites netlab: {NEEDS}", file=sys.stderr)
        return 2
    if os.geteuid() != 0:
        print("kites netlab: needs root (network namespaces, iptables, tc)", file=sys.stderr)
        return 2
    if args.clean:
        removed = clean()
        print(f"kites netlab: removed {', '.join(removed) or 'nothing'}")
        return 0
    try:
        if args.set:
            return _set(args)
        from kite.scene import load_scene

        scene = load_scene(args.scene)
        links = _links_from(args, list(dict.fromkeys(k.site for k in scene.kites)))
    except (BadLink, ValueError) as e:
        print(f"kites netlab: {e}", file=sys.stderr)
        return 2
    if args.exit_after is not None and not (math.isfinite(args.exit_after) and args.exit_after > 0):
        print(f"kites netlab: --exit-after: must be seconds > 0, got {args.exit_after}", file=sys.stderr)
        return 2
    if args.trials is not None and not (args.trials > 0 and args.json):
        print("kites netlab: --trials: needs N > 0 and --json PATH", file=sys.stderr)
        return 2
    if leftovers := clean():
        print(f"kites netlab: removed leftovers of an earlier lab: {', '.join(leftovers)}", file=sys.stderr)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if args.trials is None:
            return _lab(links, args, stop, _fly)
        expected = {site: sum(k.site == site for k in scene.kites) for site in (link.site for link in links)}
        return _trials(links, args, stop, expected)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _lab(links: list[Link], args: argparse.Namespace, stop: threading.Event, then) -> int:
    """Build the lab, start its processes, ``then(lab, args, stop)`` (its exit status), and remove it."""
    lab = Lab(links, args)
    status = 1
    try:
        lab.build()
        print(f"kites netlab: delay by {lab.mechanism}; loss by iptables statistic on INPUT; rate by tc tbf",
              flush=True)  # fmt: skip
        for site in lab.sites:
            print(f"  {site.link.site:<10} {site.ns:<16} {site.router_addr}  {describe(site.link)}", flush=True)
        lab.start()
        print(f"kites netlab: running; router {lab.viewer_endpoint} from here"
              + ("" if args.no_viewer else f"; viewer http://127.0.0.1:{args.port}"), flush=True)  # fmt: skip
        status = then(lab, args, stop)
    except RuntimeError as e:
        print(f"kites netlab: {e}", file=sys.stderr)
    finally:
        lab.stop()
        clean()
        print("kites netlab: removed the lab", flush=True)
    return status


# -- trials: how soon every site's kites reach the display ----------------------------------------------


def _trials(links: list[Link], args: argparse.Namespace, stop: threading.Event, expected: dict[str, int]) -> int:
    """``--trials N``: N labs in a row; in each, the seconds from the lab's start (every process ready) until the
    viewer's status says it draws all of a site's kites, and until a subscriber declared at that start (the
    probe, here) has a frame of each; None if not within ``TRIAL_WAIT`` s."""
    trials = []
    for n in range(args.trials):
        if stop.is_set():
            break
        record: dict = {}
        status = _lab(links, args, stop, functools.partial(_arrivals, expected=expected, record=record))
        if status != 0 or not record:
            print(f"kites netlab: trial {n + 1} failed (exit {status})", file=sys.stderr)
            record.setdefault("failed", True)
        trials.append(record)
        arrivals = [v for r in record.get("sites", {}).values() for k, v in r.items() if k != "worker_start_s"]
        print(f"kites netlab: trial {n + 1}/{args.trials}: every site's kites there after "
              f"{None if None in arrivals else max(arrivals, default=None)} s", flush=True)  # fmt: skip
    key = "drawn_s" if not args.no_viewer else "probe_s"
    times = [r["sites"][site][key] for r in trials for site in r.get("sites", {})]
    met = [r for r in trials if all((v[key] or TRIAL_WAIT + 1) <= TRIAL_FLOOR for v in r.get("sites", {}).values())
           and not r.get("failed")]  # fmt: skip
    summary = {
        "trials": len(trials),
        "within_floor": len(met),
        "floor_s": TRIAL_FLOOR,
        "measure": key,
        "worst_s": max((t for t in times if t is not None), default=None),
        "silent": sum(t is None for t in times),
    }
    report = {"transport": args.transport, "links": [dataclasses.asdict(link) for link in links],
              "delay_mechanism": "netem" if has_netem() else "nfqueue", "summary": summary,
              "trials": trials}  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2))
    print(f"kites netlab: {len(met)} of {len(trials)} trials had every site on the display within {TRIAL_FLOOR:g} s"
          f" (slowest {summary['worst_s']} s, {summary['silent']} silent)", flush=True)  # fmt: skip
    return 0 if len(met) == len(trials) == args.trials else 1


def _arrivals(lab: Lab, args: argparse.Namespace, stop: threading.Event, expected: dict[str, int],
              record: dict) -> int:  # fmt: skip
    from kite import codec

    started = time.monotonic()
    drawn: dict[str, float] = {}
    probed: dict[str, float] = {}
    lock = threading.Lock()
    want = {site.worker: expected[site.link.site] for site in lab.sites}

    def on_status(sample) -> None:
        try:
            status = codec.decode_display_status(sample.payload.to_bytes())
        except codec.Rejected:
            return
        with lock:
            for worker, seen in status.workers.items():
                if worker in want and seen.kites >= want[worker]:
                    drawn.setdefault(worker, time.monotonic() - started)

    def on_frame(sample) -> None:
        try:
            worker, _ = keys.parse_frame(str(sample.key_expr))
        except ValueError:
            return
        with lock:
            probed.setdefault(worker, time.monotonic() - started)

    def done() -> bool:
        with lock:
            return set(probed) == set(want) and (args.no_viewer or set(drawn) == set(want))

    with fabric.open_session("client", lab.viewer_endpoint, settings=args.zenoh_settings) as session:
        subscribers = [session.declare_subscriber(keys.DISPLAY_STATUS_ALL, on_status),
                       session.declare_subscriber(keys.FRAMES_ALL, on_frame)]  # fmt: skip
        try:
            while not done() and time.monotonic() - started < TRIAL_WAIT and not stop.is_set():
                stop.wait(0.05)
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
    with lock:
        record["sites"] = {
            site.link.site: {"worker_start_s": round(lab.startup[site.worker], 2),
                             "drawn_s": None if args.no_viewer else _rounded(drawn.get(site.worker)),
                             "probe_s": _rounded(probed.get(site.worker))}
            for site in lab.sites
        }  # fmt: skip
    return 0


def _rounded(seconds: float | None) -> float | None:
    return None if seconds is None else round(seconds, 3)


def _fly(lab: Lab, args: argparse.Namespace, stop: threading.Event) -> int:
    started = time.monotonic()
    with fabric.open_session("client", lab.viewer_endpoint, settings=args.zenoh_settings) as session:
        probe = Probe(lab.viewer_endpoint)
        subscriber = session.declare_subscriber(keys.FRAMES_ALL, probe.on_frame)
        try:
            while not stop.is_set():
                if args.exit_after is not None and time.monotonic() - started >= args.exit_after:
                    break
                for name, proc in lab.procs:
                    if proc.poll() is not None:
                        print(f"kites netlab: {name} exited with status {proc.returncode}", file=sys.stderr)
                        return 1
                lab.watch_links()
                stop.wait(WATCH)
        finally:
            subscriber.undeclare()
        if args.json:
            sites = [{"site": s.link.site, "delay_ms": s.link.delay_ms, "loss": s.link.loss,
                      "rate_mbit": s.link.rate_mbit, **probe.summary(s.worker)} for s in lab.sites]  # fmt: skip
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"sites": sites, "delay_mechanism": lab.mechanism}, indent=2))
    return 0
