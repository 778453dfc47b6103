"""`kites bench replay`: record and replay measured against the live piece and against the recording.

Three measurements, each on real processes over loopback:

- **lossless and on time**, at 12 kites (the iGrid 2002 scene) and at 100 (``kites up --kites
  100``): `kites record` records the live piece (``kites up --no-viewer``) for ``seconds``; then,
  into a fresh `kites router`, `kites replay` plays the file while a second `kites record` is the
  measuring subscriber. Lossless: every key's recorded payloads arrive byte for byte, in order
  (``identical``; the replay's own clean-up at the end, deleting the scene entries and tokens it
  put, comes after them and is not counted). The recording's first instant (the piece's state:
  tokens and stored values, put before the replay's clock starts) is checked for bytes, not for
  time. Timing: for each sample, its arrival at the
  subscriber minus its arrival in the recording, less the median of that (the replay's start and
  the loopback latency, one constant): ``timing_error_ms`` p50, p99 and max of its magnitude.
  Floors: p99 <= 2 ms at 12 kites, <= 5 ms at 100.
- **the recorder keeps up**: a live piece of 100 kites for ``minutes``, recorded while a plain
  subscriber on the same router (this process, the same key expressions) counts each kite's frame
  numbers and the bytes it received. ``loss`` is the frames that subscriber received and the file
  lacks, over the frames both could have seen (each kite's numbers between the later first and the
  earlier last of the two); floor < 0.1%. ``file_bytes`` against ``wire_bytes`` (payloads plus keys
  received by the plain subscriber, a lower bound of what crossed the wire): floor file <= wire.
  ``bytes_per_kite_minute`` of the file.
- The plot (``--plot``, PNG): the timing errors' distribution at 12 and 100 kites.

    kites bench replay [--quick] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

import fabric
from bench import release
from bench.network import Processes, _kites
from bench.release import fmt
from bench.viewer import _spawn
from kite import codec
from piece.live import Piece
from tape import format as tape
from tape.record import DEFAULT_KEYS

FLOOR_P99_MS = {12: 2.0, 100: 5.0}
FLOOR_LOSS = 0.001


@dataclass(frozen=True)
class Plan:
    kites: tuple[int, ...]  # the replay's sizes
    seconds: float  # recorded and replayed, each size
    long_kites: int
    minutes: float  # the recorder against a plain subscriber


FULL = Plan(kites=(12, 100), seconds=60.0, long_kites=100, minutes=10.0)
QUICK = Plan(kites=(12, 100), seconds=20.0, long_kites=100, minutes=1.0)
SMOKE = Plan(kites=(12,), seconds=4.0, long_kites=12, minutes=0.1)


def piece_args(kites: int) -> list[str]:
    return ["--no-viewer"] if kites == 12 else ["--no-viewer", "--kites", str(kites)]


def record(endpoint: str, out: Path, seconds: float | None, log: Path) -> subprocess.Popen:
    argv = [*_kites("record"), "--out", str(out), "--connect", endpoint, "--quiet", "--json", str(out) + ".json"]
    return _spawn(argv + ([] if seconds is None else ["--seconds", repr(seconds)]), log)


def wait_done(proc: subprocess.Popen, what: str, timeout: float) -> None:
    try:
        status = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise RuntimeError(f"{what} did not finish within {timeout:g} s") from None
    if status != 0:
        raise RuntimeError(f"{what} exited with {status}")


def compare(original: Path, replayed: Path) -> dict:
    """Per key: the replayed payloads against the recorded ones, and the arrival times' errors."""
    a, b = tape.by_key(original), tape.by_key(replayed)
    t0 = min(e.log_time for v in a.values() for e in v)  # the recording's first instant: its state, not timed
    identical = differing = missing = 0
    errors = []
    for k, recorded in a.items():
        got = b.get(k, [])
        n = min(len(recorded), len(got))
        missing += len(recorded) - n
        same = all(x.data == y.data for x, y in zip(recorded[:n], got[:n], strict=True))
        identical, differing = identical + (same and n == len(recorded)), differing + (not same)
        if k[1] == "sample":
            errors.extend(y.log_time - x.log_time for x, y in zip(recorded[:n], got[:n], strict=True)
                          if x.log_time > t0)  # fmt: skip
    extra = {k: len(v) - len(a.get(k, [])) for k, v in b.items() if len(v) > len(a.get(k, []))}
    cleanup_only = all(k[2] == "delete" and n == 1 for k, n in extra.items())
    e = np.asarray(errors, float) / 1e6
    dev = np.abs(e - np.median(e)) if len(e) else e
    return {
        "keys": len(a), "keys_identical": identical, "keys_differing": differing, "samples_missing": missing,
        "extra_after": sum(extra.values()), "extra_are_the_clean_up": cleanup_only,
        "samples": int(len(e)),
        "timing_error_ms": {
            "p50": float(np.percentile(dev, 50)) if len(dev) else None,
            "p99": float(np.percentile(dev, 99)) if len(dev) else None,
            "max": float(dev.max()) if len(dev) else None,
        },
        "_deviations_ms": dev,
    }  # fmt: skip


def replay_row(kites: int, plan: Plan, folder: Path, progress) -> dict:
    task = progress.add_task(f"{kites} kites: record {plan.seconds:g} s, then replay it", total=3)
    original = folder / f"live-{kites}.mcap"
    with Piece(folder / f"piece-{kites}", *piece_args(kites)) as piece:
        time.sleep(2.0)  # every worker past its first frames
        wait_done(record(piece.endpoint, original, plan.seconds, folder / f"rec-{kites}.out"), "kites record",
                  plan.seconds + 60)  # fmt: skip
    progress.advance(task)
    replayed = folder / f"replayed-{kites}.mcap"
    (folder / f"router-{kites}").mkdir()
    with Processes(folder / f"router-{kites}") as procs:
        endpoint = procs.router()
        sub = record(endpoint, replayed, None, folder / f"sub-{kites}.out")
        time.sleep(2.0)  # its subscriptions declared
        out = folder / f"replay-{kites}.json"
        wait_done(_spawn([*_kites("replay"), str(original), "--connect", endpoint, "--quiet", "--json", str(out)],
                         folder / f"replay-{kites}.out"), "kites replay", plan.seconds + 60)  # fmt: skip
        progress.advance(task)
        time.sleep(1.0)
        sub.send_signal(signal.SIGINT)
        wait_done(sub, "the measuring kites record", 30)
    row = compare(original, replayed)
    row["kites"] = kites
    row["replay"] = json.loads(out.read_text())
    progress.advance(task)
    return row


class Counter:
    """A plain subscriber on the recorder's key expressions: each kite's frame numbers, and the bytes."""

    def __init__(self):
        self.lock = threading.Lock()
        self.seqs: dict[tuple[str, str], list[int]] = defaultdict(list)
        self.arrivals: list[tuple[int, int]] = []  # (unix ns, payload and key bytes)

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with self.lock:
            self.arrivals.append((time.time_ns(), len(payload) + len(key)))
        if key.endswith("/stream"):
            try:
                numbers = frame_numbers(payload)
            except codec.Rejected:
                return
            with self.lock:
                for kite, seq in numbers:
                    self.seqs[kite].append(seq)


def frame_numbers(batch: bytes) -> list[tuple[tuple[str, str], int]]:
    """((worker, kite), seq) of each kite frame a stream batch carries (a segmented frame once: segment 0)."""
    head = codec.decode_batch_header(batch)
    return (
        [((head.worker, kite), seq) for kite, seq in zip(head.kites, head.seqs, strict=True)] if head.seg == 0 else []
    )


def recorded(path: Path) -> tuple[dict[tuple[str, str], list[int]], int, int]:
    """Each kite's frame numbers in a recording, and its first and last arrival times (unix ns): one pass."""
    seqs, first, last = defaultdict(list), None, None
    for e in tape.read(path):
        first = e.log_time if first is None else first
        last = e.log_time
        if e.channel.key.endswith("/stream") and e.channel.kind == "put":
            for kite, seq in frame_numbers(e.data):
                seqs[kite].append(seq)
    return seqs, first, last


def keeps_up(plan: Plan, folder: Path, progress) -> dict:
    seconds = plan.minutes * 60
    task = progress.add_task(f"{plan.long_kites} kites recorded for {plan.minutes:g} min beside a plain subscriber",
                             total=seconds)  # fmt: skip
    path = folder / "long.mcap"
    counter = Counter()
    with Piece(folder / "piece-long", *piece_args(plan.long_kites)) as piece:
        with fabric.open_session("client", connect=[piece.endpoint]) as session:
            subs = [session.declare_subscriber(e, counter) for e in DEFAULT_KEYS]
            try:
                time.sleep(2.0)
                rec = record(piece.endpoint, path, seconds, folder / "rec-long.out")
                t0 = time.monotonic()
                while rec.poll() is None and time.monotonic() - t0 < seconds + 60:
                    time.sleep(1.0)
                    progress.update(task, completed=min(seconds, time.monotonic() - t0))
                wait_done(rec, "kites record", 60)
                time.sleep(0.5)
            finally:
                for s in subs:
                    s.undeclare()
    summary = json.loads(Path(str(path) + ".json").read_text())
    got, first, last = recorded(path)
    lost = expected = 0
    for k, plain in counter.seqs.items():
        mine = got.get(k, [])
        if not mine:
            continue
        lo, hi = max(min(plain), min(mine)), min(max(plain), max(mine))
        theirs = {s for s in plain if lo <= s <= hi}
        expected += len(theirs)
        lost += len(theirs - set(mine))
    kites_missing = len(set(counter.seqs) - set(got))
    wire = sum(n for t, n in counter.arrivals if first <= t <= last)
    return {
        "kites": plan.long_kites, "minutes": plan.minutes, "frames_plain_in_window": expected,
        "frames_missing_from_file": lost, "loss": lost / expected if expected else float("nan"),
        "kites_missing_from_file": kites_missing, "file_bytes": summary["file_bytes"],
        "wire_bytes_over_the_recording": wire, "payload_bytes_recorded": summary["payload_bytes"],
        "bytes_per_kite_minute": summary["bytes_per_kite_minute"], "recorder_summary": summary,
    }  # fmt: skip


def measure(plan: Plan, progress) -> dict:
    with tempfile.TemporaryDirectory(prefix="kites-bench-replay-") as tmp:
        folder = Path(tmp)
        rows = [replay_row(k, plan, folder, progress) for k in plan.kites]
        long = keeps_up(plan, folder, progress)
    deviations = {r["kites"]: r.pop("_deviations_ms") for r in rows}
    floors = {}
    for r in rows:
        limit = FLOOR_P99_MS.get(r["kites"])
        ok = r["keys_differing"] == 0 and r["samples_missing"] == 0 and r["extra_are_the_clean_up"]
        floors[f"lossless_{r['kites']}_kites"] = ok
        if limit is not None:
            floors[f"timing_p99_le_{limit:g}ms_{r['kites']}_kites"] = (r["timing_error_ms"]["p99"] or 1e9) <= limit
    floors["recorder_loss_lt_0_1_percent"] = long["loss"] < FLOOR_LOSS
    floors["file_le_wire_bytes"] = long["file_bytes"] <= long["wire_bytes_over_the_recording"]
    return {"plan": dataclasses.asdict(plan), "rows": rows, "long": long, "floors": floors,
            "_deviations": deviations}  # fmt: skip


def plot(deviations: dict[int, np.ndarray], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for kites, dev in sorted(deviations.items()):
        if len(dev):
            x = np.sort(dev)
            ax.plot(x, 1 - np.arange(len(x)) / len(x), label=f"{kites} kites ({len(x)} samples)")
            limit = FLOOR_P99_MS.get(kites)
            if limit:
                ax.axvline(limit, ls=":", color=ax.lines[-1].get_color())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("|replayed arrival - recorded arrival - median| (ms)")
    ax.set_ylabel("fraction of samples above")
    ax.axhline(0.01, color="grey", lw=0.5)
    ax.set_title("kites replay: timing at a subscriber (dotted: the p99 floors)")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_tables(result: dict) -> None:
    t = release.table("kites replay on loopback: a recording of the live piece, played into a fresh router",
                      "kites", "keys identical", "samples missing", "timing p50 (ms)", "p99 (ms)", "max (ms)",
                      "p99 floor")  # fmt: skip
    for r in result["rows"]:
        e = r["timing_error_ms"]
        t.add_row(str(r["kites"]), f"{r['keys_identical']} of {r['keys']}", str(r["samples_missing"]), fmt(e["p50"]),
                  fmt(e["p99"]), fmt(e["max"]), fmt(FLOOR_P99_MS.get(r["kites"])))  # fmt: skip
    release.console.print(t)
    long = result["long"]
    release.console.print(
        f"kites record, {long['kites']} kites for {long['minutes']:g} min: {long['frames_missing_from_file']} of "
        f"{long['frames_plain_in_window']} frames a plain subscriber received are missing from the file "
        f"({fmt(100 * long['loss'])} %, floor < {FLOOR_LOSS * 100:g} %); file {long['file_bytes']:,} bytes against "
        f"{long['wire_bytes_over_the_recording']:,} received (payloads and keys); "
        f"{fmt(long['bytes_per_kite_minute'])} bytes a kite-minute"
    )
    failed = [k for k, ok in result["floors"].items() if not ok]
    release.console.print("floors: " + ("all met" if not failed else "NOT met: " + ", ".join(failed)))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, f"{QUICK.seconds:g} s replays and {QUICK.minutes:g} min of recording")
    parser.add_argument("--plot", type=Path, metavar="PATH", help="write the timing errors' distribution as a PNG")


def run(args: argparse.Namespace) -> int:
    def note(plan: Plan) -> str:
        sizes = ", ".join(map(str, plan.kites))
        return f"; replays of {plan.seconds:g} s at {sizes} kites, {plan.minutes:g} min recorded"

    def tables(result: dict) -> None:
        deviations = result.pop("_deviations")
        if args.plot:
            plot(deviations, args.plot)
        print_tables(result)

    return release.run_planned(args, (SMOKE, QUICK, FULL), measure, tables, note)
