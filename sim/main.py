"""`kites sim`: a worker process (kiteSim) flying a scene's kites over a Zenoh router.

    kites sim --connect tcp/127.0.0.1:7447 --scene scenes/default.toml --name w1
    kites sim --scene scenes/igrid2002.toml --name tokyo --site Tokyo --kites-of Tokyo   # one site's kites
    kites sim --scene scenes/default.toml --name w1 --cfg transport/link/tx/queue/size/interactive_high:16

It prints one ``ready`` line on stdout once it flies (after the numba kernels are compiled
or loaded, the stored wind fetched and the liveliness token declared), runs until SIGINT
or SIGTERM, then closes its session and exits 0. A bad scene, name or endpoint is one line
on stderr and exit status 2 (a bad --cfg or --zenoh-config: argparse's). A router that is not up yet is
waited for, for ever.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
import tomllib
from pathlib import Path

import numba
import zenoh

import fabric
from kite import codec, keys
from kite.scene import MAX_KITES, Scene, SceneError, load_scene
from sim.worker import REST_FPS, UNSEEN_FPS, Worker

log = logging.getLogger("kites.sim")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

REPLICA_SPACING = 1.0  # m along y between the copies of --kites


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help=f"the router's Zenoh endpoint (default: the Zenoh settings' connect/endpoints, else "
        f"{fabric.DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--scene", required=True, type=Path, metavar="FILE", help="scene file (TOML)")
    parser.add_argument("--name", required=True, help="this worker's name, [A-Za-z0-9_-]{1,64}")
    parser.add_argument("--site", default="", help="where the worker runs (free text, for the status)")
    parser.add_argument("--fps", type=float, help="frames/s published per kite (default: the scene's, 60)")
    parser.add_argument("--encoding", choices=codec.ENCODINGS, default="dpcm8", help="frame encoding (default dpcm8)")
    parser.add_argument(
        "--segments",
        type=int,
        default=1,
        metavar="N",
        help="send each kite's frame as N segments of its columns, published separately (default 1: whole frames)",
    )
    parser.add_argument(
        "--key-every",
        type=int,
        default=codec.KEY_EVERY,
        metavar="N",
        help=f"on the display stream, a key frame every N frames of a kite; a lost frame costs at most N "
        f"(default {codec.KEY_EVERY}; 1: every frame stands alone)",
    )
    parser.add_argument(
        "--batch-kites",
        type=int,
        default=codec.BATCH_KITES,
        metavar="N",
        help=f"kites a stream batch holds at most (default {codec.BATCH_KITES})",
    )
    parser.add_argument("--threads", type=int, default=1, help="numba threads for stepping (default 1)")
    parser.add_argument(
        "--unseen-fps",
        type=float,
        default=UNSEEN_FPS,
        metavar="F",
        help=f"frames/s of a kite no display's camera sees (default {UNSEEN_FPS:g}; the --fps value: never lower)",
    )
    parser.add_argument(
        "--rest-fps",
        type=float,
        default=REST_FPS,
        metavar="F",
        help=f"frames/s of a kite at rest (default {REST_FPS:g}; the --fps value: never lower)",
    )
    parser.add_argument(
        "--kites-of",
        metavar="SITE",
        help="fly only the scene's kites whose site is SITE (one worker per site; '' for the kites with none)",
    )
    parser.add_argument(
        "--kites",
        type=int,
        metavar="N",
        help="fly N copies of the scene's first kite (of SITE with --kites-of) instead, named NAME-0, NAME-1, ...",
    )
    fabric.add_zenoh_arguments(parser)


def kites_of(scene: Scene, site: str) -> Scene:
    """``scene`` with only the kites whose ``site`` is ``site``; SceneError naming --kites-of if none is."""
    kites = tuple(k for k in scene.kites if k.site == site)
    if not kites:
        sites = ", ".join(map(repr, dict.fromkeys(k.site for k in scene.kites)))
        raise SceneError(scene.source, "--kites-of", f"no kite has site {site!r}; the scene's sites are {sites}")
    return dataclasses.replace(scene, kites=kites)


def replicate(scene: Scene, n: int, prefix: str | None = None) -> Scene:
    """``scene`` with its first kite flown ``n`` times, ``REPLICA_SPACING`` apart along y, named
    ``<prefix>-<i>`` (the worker's name, so that copies flown by different workers never share a
    name; default: the kite's own)."""
    first = scene.kites[0]
    base = (prefix or first.name)[: 64 - len(str(n)) - 1]
    x, y, z = first.head
    kites = tuple(
        dataclasses.replace(first, name=f"{base}-{i}", head=(x, y + i * REPLICA_SPACING, z)) for i in range(n)
    )
    return dataclasses.replace(scene, kites=kites)


def run(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    zenoh.init_log_from_env_or("error")
    try:
        scene = load_scene(args.scene)
        kite_defaults = tomllib.loads(Path(args.scene).read_text("utf-8")).get("kite", {})
        if args.kites_of is not None:
            scene = kites_of(scene, args.kites_of)
    except SceneError as error:
        return _usage(str(error))
    try:
        keys.check_name(args.name, "--name")
    except keys.BadKey as error:
        return _usage(str(error))
    if args.fps is not None and not 0 < args.fps <= 1000:
        return _usage(f"--fps: must be a number of frames/s in (0, 1000], got {args.fps:g}")
    for flag, rate in (("--unseen-fps", args.unseen_fps), ("--rest-fps", args.rest_fps)):
        if not 0 < rate <= 1000:
            return _usage(f"{flag}: must be a number of frames/s in (0, 1000], got {rate:g}")
    if not 1 <= args.segments <= codec.MAX_SEGMENTS:
        return _usage(f"--segments: must be 1 to {codec.MAX_SEGMENTS}, got {args.segments}")
    if not 1 <= args.key_every <= codec.MAX_KEY_EVERY:
        return _usage(f"--key-every: must be 1 to {codec.MAX_KEY_EVERY}, got {args.key_every}")
    if not 1 <= args.batch_kites <= codec.MAX_BATCH_KITES:
        return _usage(f"--batch-kites: must be 1 to {codec.MAX_BATCH_KITES}, got {args.batch_kites}")
    if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
        return _usage(
            f"--threads: must be 1 to {numba.config.NUMBA_NUM_THREADS} (the cores numba sees), got {args.threads}"
        )
    if args.kites is not None:
        if not 1 <= args.kites <= MAX_KITES:
            return _usage(f"--kites: must be 1 to {MAX_KITES}, got {args.kites}")
        scene = replicate(scene, args.kites, prefix=args.name)
    try:
        fabric.config("client", connect=args.connect, settings=args.zenoh_settings)
    except zenoh.ZError as error:
        return _usage(f"--connect: not a Zenoh endpoint (<protocol>/<address>): {args.connect!r} ({error})")
    numba.set_num_threads(args.threads)
    worker = Worker(
        scene,
        args.name,
        site=args.site,
        connect=args.connect,
        zenoh_settings=args.zenoh_settings,
        fps=args.fps,
        encoding=args.encoding,
        kite_defaults=kite_defaults,
        segments=args.segments,
        unseen_fps=args.unseen_fps,
        rest_fps=args.rest_fps,
        key_every=args.key_every,
        batch_kites=args.batch_kites,
    )
    stop = threading.Event()
    previous = {}

    def on_signal(number, _frame) -> None:
        log.info("%s: stopping", signal.Signals(number).name)
        stop.set()
        restore()  # a second signal acts as if we had not caught the first: a stuck stop can be interrupted

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    previous.update({sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS})
    try:
        worker.run(stop)
    finally:
        restore()
    return 0


def _usage(message: str) -> int:
    print(f"kites sim: {message}", file=sys.stderr)
    return 2
