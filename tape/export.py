"""`kites export`: a recording as one page that plays in a browser, with no router and no worker.

    kites export show.mcap --out show/ [--from S] [--to S] [--fps 30]

It writes ``show/index.html``, which opens from its folder (file://, no server): viser's own page
with the scene embedded, played by viser's own player (pause, a time slider, speeds, looping).

**How.** The viewer's scene is built by the viewer's code on a viser server that no browser
joins (loopback, a free port, its banner not printed): the room (``viewer.scene.build_room``,
the first camera too) and the kites as the viewer draws them (``viewer.kites``: each kite's
imagery sampled at its triangles and snapped to the palette, one merged mesh a colour). viser's
scene serializer (``server.get_scene_serializer()``) records every message of it, and
``as_html`` puts the recording into viser's page as base64. The recording is read as a viewer
would have received it: every stream batch decoded in arrival order (a ``StreamDecoder`` a
worker), a worker's kites shown while its liveliness token is up (every streaming worker, if the
recording has no tokens), each kite's imagery from its scene entry. Every 1/fps s of the
recording's arrival times (its time 0 is its first message, as for ``kites replay``) the newest
positions are drawn (``KiteMeshes.draw``: only the meshes whose kites moved) and the serializer's
clock moves on 1/fps s. The vertices go in as the int16 millimetres the viewer sends
(``viewer.viser_seam.SerializedVertices``): viser's public setter casts to float32, which
compressed 18% larger (0.61 against 0.52 of the int16 bytes) and is twice the page's memory.

**Why viser's page in one file.** It is the viewer's look with no code of ours in the browser;
one file because a page opened from file:// may fetch nothing, not even a ``.viser`` file beside
it (viser's ``?playbackPath=`` player fetches). The cost is size: viser's player takes whole
vertex arrays, so a frame of the iGrid scene is up to 5,157 vertices (31 kB) with no delta on
the one before, zstd'd once over the whole recording (level 12) and then base64.

**Measured** (30 s of the iGrid 2002 scene, 12 kites of 5 x 50, on the project's 2-core
machine): at 30 fps (the default) 900 frames and a 19.6 MB page (28 MB of vertices, 14.1 MB
of zstd, 18.8 MB in base64, and viser's 0.8 MB client), exported in 4 to 7 s (in one run 2.0 s
decoding the stream, 0.9 s drawing, 2.5 s compressing); 15 fps 10.9 MB, 60 fps (the viewer's
rate) 33.4 MB. Headless chromium has decoded the page 1.9 s after it starts opening it (0.9 s
for a 1 s export); its software WebGL then takes 12 s more to draw the first frame, as long for
the 1 s export. About 0.65 MB a second of twelve kites: of a long show, export the minutes that
matter.

Bad input (a missing file, not a Kites recording, no kite frames in it, ``--from`` past its end,
``--to`` not after ``--from``, an existing page without ``--force``) is one line and exit 1 or 2
and writes nothing: the page is written last, to a temporary file renamed into place, and a
folder made for it is removed again if writing fails.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from kite import codec, keys
from kite.codec import Rejected, Rejections
from viewer import imagery, viser_seam
from viewer.kites import KiteMeshes, build_layout, look
from viewer.scene import build_room

from .format import BadRecording, Entry, Tail, read

log = logging.getLogger("kites.export")

FPS = 30.0  # frames a second of the page, by default
FPS_LIMIT = 60.0  # the viewer's own rate: more would repeat frames
PROGRESS_S = 1.0  # s between progress lines
PAGE = "index.html"


def bounded(low: float, high: float, what: str):
    """An argparse type: a number from ``low`` to ``high`` (``what`` says of what, for the error)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


seconds_in = bounded(0.0, 1e9, "a number of seconds, at least 0")
frame_rate = bounded(1.0, FPS_LIMIT, f"1 to {FPS_LIMIT:g} frames a second")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="a recording of `kites record`")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help=f"the folder to write the page into ({PAGE}; made if missing)")  # fmt: skip
    parser.add_argument("--from", dest="start", type=seconds_in, default=0.0, metavar="S",
                        help="begin S s into the recording (default 0)")  # fmt: skip
    parser.add_argument("--to", dest="end", type=seconds_in, metavar="S",
                        help="end S s into the recording (default: its end)")  # fmt: skip
    parser.add_argument("--fps", type=frame_rate, default=FPS, metavar="N",
                        help=f"frames a second of the page (default {FPS:g}; its size grows with them)")  # fmt: skip
    parser.add_argument("--force", action="store_true", help=f"overwrite DIR/{PAGE} if it exists")
    parser.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")


class Failed(Exception):
    """What stops an export, as one line for a person; ``status`` is the exit status."""

    def __init__(self, line: str, status: int = 1):
        super().__init__(line)
        self.status = status


# -- what the recording holds ----------------------------------------------------------------------


@dataclass
class Survey:
    """A first pass over the recording: how long it is and what it has (reading it costs 0.15 s for 30 s)."""

    first: int | None = None  # ns, the first entry's arrival: the recording's time 0
    last: int | None = None
    streams: int = 0  # stream batches
    tokens: bool = False  # whether any worker's liveliness token was recorded
    tail: Tail = field(default_factory=Tail)

    @property
    def seconds(self) -> float:
        return 0.0 if self.first is None else (self.last - self.first) / 1e9


def survey(path: Path) -> Survey:
    found = Survey()
    for entry in read(path, found.tail):
        found.first = entry.log_time if found.first is None else found.first
        found.last = entry.log_time
        key = entry.channel.key
        if entry.channel.source == "liveliness":
            found.tokens |= _parsed(keys.parse_alive_sim, key) is not None
        elif _parsed(keys.parse_stream, key) is not None:
            found.streams += 1
    return found


def _parsed(parse, key: str):
    try:
        return parse(key)
    except keys.BadKey:
        return None


@dataclass(slots=True)
class Kite:
    worker: str
    rows: int
    cols: int
    positions: np.ndarray  # (rows * cols, 3) float32, m: its newest frame


class Piece:
    """The piece as the viewer's feed would have seen it, entry by entry: the kites' newest frames,
    their scene entries and the workers alive.

    ``by_tokens`` False (a recording without liveliness tokens) counts every worker that streams as alive.
    """

    def __init__(self, by_tokens: bool, rejections: Rejections):
        self.by_tokens = by_tokens
        self.rejections = rejections
        self.kites: dict[str, Kite] = {}
        self.fresh: set[str] = set()  # kites with a new frame since the last ``take_fresh``
        self.entries: dict[str, codec.SceneEntry] = {}
        self.workers: set[str] = set()
        self.decoders: dict[str, codec.StreamDecoder] = {}

    def apply(self, entry: Entry) -> None:
        key, channel = entry.channel.key, entry.channel
        try:
            if channel.source == "liveliness":
                if (worker := _parsed(keys.parse_alive_sim, key)) is not None:
                    self._worker(worker, channel.kind == "put")
            elif (worker := _parsed(keys.parse_stream, key)) is not None:
                if channel.kind == "put":
                    self._batch(worker, entry.data)
            elif (kite := _parsed(keys.parse_scene, key)) is not None:
                if channel.kind == "put":
                    self.entries[kite] = codec.decode_scene_entry(entry.data, kite)
                else:
                    self.entries.pop(kite, None)
        except Rejected as e:
            self.rejections.add(key, e)

    def _batch(self, worker: str, payload: bytes) -> None:
        decoder = self.decoders.get(worker)
        if decoder is None:
            decoder = self.decoders[worker] = codec.StreamDecoder()
        batch = decoder.decode(payload, worker)
        if not self.by_tokens:
            self.workers.add(worker)
        rows, cols = batch.header.rows, batch.header.kite_cols
        for kite, positions in zip(batch.kites, batch.positions, strict=True):
            self.kites[kite] = Kite(worker, rows, cols, positions)
            self.fresh.add(kite)

    def _worker(self, worker: str, alive: bool) -> None:
        if alive:
            self.workers.add(worker)
            return
        self.workers.discard(worker)
        self.decoders.pop(worker, None)
        for kite in [k for k, shown in self.kites.items() if shown.worker == worker]:
            del self.kites[kite]

    def shown(self) -> tuple[tuple[str, int, int, str], ...]:
        """(kite, rows, cols, imagery) of every kite the viewer would draw now, sorted, as the viewer's ``shown``."""

        def imagery_of(kite: str) -> str:
            entry = self.entries.get(kite)
            return entry.imagery if entry is not None and entry.imagery else imagery.DEFAULT

        return tuple((name, kite.rows, kite.cols, imagery_of(name))
                     for name, kite in sorted(self.kites.items()) if kite.worker in self.workers)  # fmt: skip

    def take_fresh(self) -> set[str]:
        fresh, self.fresh = self.fresh, set()
        return fresh


# -- the page ---------------------------------------------------------------------------------------


class Scene:
    """The viewer's room and kites on a viser server no browser joins, recorded by its scene serializer."""

    def __init__(self, fps: float):
        self.period = 1.0 / fps
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner names a server no one is to open
            self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self.serializer = self.server.get_scene_serializer()
        build_room(self.server)
        self.meshes = KiteMeshes(self.server, viser_seam.SerializedVertices(self.serializer))
        self.frames = 0
        self.kites_seen: set[str] = set()
        self.shown: tuple = ()  # (kite, rows, cols, imagery) of the kites drawn
        self._stacked = np.zeros((0, 3), np.float32)

    def frame(self, piece: Piece) -> None:
        """Draw the piece as it is now, then move the serializer's clock on by a frame."""
        shown = piece.shown()
        fresh = piece.take_fresh()
        if shown != self.shown:
            layout = build_layout([look(kite, rows, cols, name) for kite, rows, cols, name in shown])
            self._stacked = np.zeros((layout.n_points, 3), np.float32)
            for kite, *_rest in shown:
                self._stacked[layout.span(kite)] = piece.kites[kite].positions
            if shown:
                self.meshes.show(layout, self._stacked)
            else:
                self.meshes.clear()
            self.shown = shown
            self.kites_seen.update(kite for kite, *_rest in shown)
        elif fresh and self.meshes.layout is not None:
            layout = self.meshes.layout
            for kite in fresh & set(layout.names):
                self._stacked[layout.span(kite)] = piece.kites[kite].positions
            self.meshes.draw(self._stacked)
        self.serializer.insert_sleep(self.period)
        self.frames += 1

    def page(self, title: str) -> str:
        """The page: viser's, the recording embedded, called ``title``."""
        html = self.serializer.as_html()
        return html.replace("<title>Viser</title>", f"<title>{_escape(title)}</title>", 1)

    def close(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):  # and its "Server stopped"
            self.server.stop()


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


# -- the command ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Window:
    """The part of the recording exported: arrival times in ns, and the frames in it."""

    start: int
    end: int
    frames: int
    period: int  # ns


def window(found: Survey, start_s: float, end_s: float | None, fps: float, path: Path) -> Window:
    if found.first is None:
        raise Failed(f"kites export: {path} holds no messages")
    if found.streams == 0:
        raise Failed(f"kites export: {path} holds no kite frames (nothing on {keys.STREAMS_ALL}): nothing to show")
    if start_s > found.seconds:
        raise Failed(f"kites export: --from {start_s:g} is past the end of {path} ({found.seconds:.1f} s)")
    end_s = found.seconds if end_s is None else min(end_s, found.seconds)
    frames = max(1, int(round((end_s - start_s) * fps)))
    period = int(round(1e9 / fps))
    return Window(found.first + int(start_s * 1e9), found.first + int(end_s * 1e9), frames, period)


class Progress:
    """A line on stderr at most every ``PROGRESS_S``: rewritten in place on a terminal, else one a line."""

    def __init__(self, quiet: bool):
        self.quiet, self.tty = quiet, sys.stderr.isatty()
        self._last = time.monotonic()
        self._shown = False

    def say(self, line: str, now: bool = False) -> None:
        if self.quiet or (not now and time.monotonic() - self._last < PROGRESS_S):
            return
        self._last = time.monotonic()
        print(f"\r{line}\033[K" if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)
        self._shown = True

    def done(self) -> None:
        if self._shown and self.tty:
            print(file=sys.stderr)


@dataclass(frozen=True)
class Exported:
    page: str
    kites: frozenset[str]  # every kite shown at some frame
    rejections: Rejections  # the payloads refused


def export(path: Path, found: Survey, span: Window, fps: float, progress: Progress) -> Exported:
    """The page of ``span`` of the recording at ``path``."""
    rejections = Rejections(log)
    piece = Piece(found.tokens, rejections)
    scene = Scene(fps)
    try:
        at = span.start  # ns: the next frame's time
        for entry in read(path):
            while entry.log_time > at and scene.frames < span.frames:
                scene.frame(piece)
                at = span.start + scene.frames * span.period
                progress.say(f"kites export: {(at - found.first) / 1e9:6.1f} s  {scene.frames} of {span.frames} "
                             f"frames  {len(scene.shown)} kites")  # fmt: skip
            if scene.frames >= span.frames:
                break
            piece.apply(entry)
        while scene.frames < span.frames:  # the recording ended before the last frame's time: hold its last state
            scene.frame(piece)
        progress.say(f"kites export: {scene.frames} frames of {len(scene.kites_seen)} kites; compressing", now=True)
        start_s = (span.start - found.first) / 1e9
        title = f"Kites: {path.name} {start_s:.1f} to {start_s + span.frames / fps:.1f} s"
        return Exported(scene.page(title), frozenset(scene.kites_seen), rejections)
    finally:
        scene.close()


def write_page(out: Path, page: str) -> None:
    """``out/index.html`` = ``page``, through a temporary file renamed into place; a folder this made is
    removed again if writing fails."""
    made = None  # the outermost folder this makes
    if not out.exists():
        made = out
        while not made.parent.exists():
            made = made.parent
    temporary = out / f".{PAGE}.{os.getpid()}.partial"
    try:
        out.mkdir(parents=True, exist_ok=True)
        with open(temporary, "w", encoding="utf-8") as f:
            f.write(page)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, out / PAGE)
    except BaseException:
        temporary.unlink(missing_ok=True)
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)
        raise


def run(args: argparse.Namespace) -> int:
    started = time.monotonic()
    try:
        if args.end is not None and args.end <= args.start:
            raise Failed(f"kites export: --to {args.end:g} must be after --from {args.start:g}", 2)
        path, out = args.recording, args.out
        if not path.exists():
            raise Failed(f"kites export: {path}: no such file")
        if not path.is_file():
            raise Failed(f"kites export: {path}: not a file")
        if out.exists() and not out.is_dir():
            raise Failed(f"kites export: --out {out}: exists and is not a folder")
        if (out / PAGE).exists() and not args.force:
            raise Failed(f"kites export: {out / PAGE} exists (--force to overwrite it)")
        found = survey(path)
        span = window(found, args.start, args.end, args.fps, path)
        if not found.tail.complete:
            print(f"kites export: {path}: {found.tail.describe()}", file=sys.stderr)
        progress = Progress(args.quiet)
        exported = export(path, found, span, args.fps, progress)
        progress.done()
        if not exported.kites:
            raise Failed(f"kites export: no kite of {path} is shown between {args.start:g} and "
                         f"{(span.end - found.first) / 1e9:.1f} s (no frame of a live worker)")  # fmt: skip
        write_page(out, exported.page)
    except Failed as e:
        print(e, file=sys.stderr)
        return e.status
    except BadRecording as e:
        print(f"kites export: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"kites export: {e.filename or args.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    seconds, size = span.frames / args.fps, (out / PAGE).stat().st_size
    refused = exported.rejections.total
    print(f"kites export: wrote {out / PAGE}: {seconds:.1f} s at {args.fps:g} fps ({span.frames} frames) of "
          f"{len(exported.kites)} kites, {size / 1e6:.1f} MB, in {time.monotonic() - started:.1f} s"
          f"{f'; {refused} payloads refused' if refused else ''}; open it in a browser: "
          f"{(out / PAGE).resolve().as_uri()}")  # fmt: skip
    return 0
