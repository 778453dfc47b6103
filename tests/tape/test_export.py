"""`kites export` (tape/export.py): a recording of a real piece as a page that plays with no router and no worker.

One recording serves the module: `kites up --no-viewer` flying scenes/igrid2002.toml (a real
router and four workers), recorded by `kites record` for 32 s and then stopped. The real command
exports 30 s of it (``--from 1 --to 31``), and headless chromium opens the page from its folder
(file://) with nothing of the piece running. The page is looked at from straight above (viser's
page takes its first camera from the URL), where the twelve tails fan out apart until the
upwind ones blow over the CAVE; the player is paused at the first and the last frame in which
every kite is apart, and there each kite's points in the recording at that frame's time are
projected to pixels: those no other kite covers must show the colours of the kite's own imagery
(and, as a check of the check, mostly fail with another site's).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlencode

import numpy as np
import pytest
import viser.transforms as tf

from kite import codec, keys
from piece.cli import main
from tape.format import Channel, FileInfo, TapeWriter, read
from tests import rig
from tests.browser import screen
from viewer.imagery import PALETTES
from viewer.scene import CAMERA_FOV

KITES = [sys.executable, "-m", "piece.cli"]
RECORD_S = 32.0
FROM, TO, FPS = 1.0, 31.0, 30.0  # the export: 30 s at the default rate
KITE_COUNT = 12
TIME_FIELD = "input.mantine-NumberInput-input"  # viser's player: the time, once it has decoded the recording

# The page's camera: HEIGHT m straight above the CAVE's centre, +y up on the screen (OpenCV axes:
# the camera's +x is the world's +x, its +y (down the screen) the world's -y, it looks along -z).
HEIGHT = 16.0
TOP_DOWN = codec.Camera(position=(0.0, 0.0, HEIGHT), wxyz=tuple(tf.SO3.from_x_radians(np.pi).wxyz), fov=CAMERA_FOV,
                        look_at=(0.0, 0.0, 0.0), time=0.0)  # fmt: skip
QUERY = urlencode({"initialCameraPosition": f"0,0,{HEIGHT}", "initialCameraLookAt": "0,0,0",
                   "initialCameraUp": "0,1,0"})  # fmt: skip

# A kite is shown when enough of its points that no other kite covers show its own imagery.
CLEAR_PX = 12.0  # no point of another kite nearer the camera projects closer than this
MIN_CLEAR = 15
OWN = 0.4  # of its clear points at least this fraction show one of its imagery's colours
OWN_OVER_FOREIGN = 3.0  # and at least this many times as many as show only another imagery's


# -- the recording and the export, once per module ---------------------------------------------------


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def recording(folder) -> Path:
    """32 s of `kites up --no-viewer` flying the iGrid 2002 scene, recorded by `kites record`; the piece stopped."""
    endpoint, path, log = rig.endpoint_at(rig.free_port()), folder / "igrid.mcap", folder / "up.log"
    command = [*KITES, "up", "--no-viewer", "--listen", endpoint, "--port", str(rig.free_port()),
               "--state-dir", str(folder / "state")]  # fmt: skip
    with open(log, "wb") as output:
        up = subprocess.Popen(command, cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 240.0
        while "kites up: running" not in log.read_text():
            assert up.poll() is None and time.monotonic() < deadline, f"no kites up:\n{log.read_text()[-3000:]}"
            time.sleep(0.2)
        done = subprocess.run([*KITES, "record", "--out", str(path), "--seconds", str(RECORD_S), "--connect",
                               endpoint, "--quiet"], cwd=rig.ROOT, capture_output=True, text=True,
                              timeout=RECORD_S + 60)  # fmt: skip
        assert done.returncode == 0, done.stderr
    finally:
        rig.stop(up, timeout=40.0)
    return path


@pytest.fixture(scope="module")
def exported(folder, recording) -> tuple[Path, subprocess.CompletedProcess]:
    """(the folder, the command's run): 30 s of the recording exported by `kites export` at its default rate."""
    out = folder / "show"
    done = subprocess.run([*KITES, "export", str(recording), "--out", str(out), "--from", str(FROM), "--to", str(TO)],
                          cwd=rig.ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return out, done


@pytest.fixture(scope="module")
def browser():
    with screen.chromium() as chromium:
        yield chromium


# -- what the recording says and what the page shows ---------------------------------------------------

Kites = dict[str, tuple[str, np.ndarray]]  # kite -> (its imagery, (rows, cols, 3) its points, m)


def recorded_kites(recording: Path, times_s: list[float]) -> list[Kites]:
    """At each of ``times_s`` (s into the recording, from its first message; ascending), each kite's
    imagery (its scene entry's) and points in its newest frame then, decoded as a viewer decodes them."""
    first, decoders, points, imageries, states = None, {}, {}, {}, []
    for entry in read(recording):
        first = entry.log_time if first is None else first
        while len(states) < len(times_s) and entry.log_time > first + times_s[len(states)] * 1e9:
            states.append({kite: (imageries.get(kite, ""), p) for kite, p in points.items()})
        if len(states) == len(times_s):
            break
        key = entry.channel.key
        if key.endswith("/stream"):
            worker = keys.parse_stream(key)
            batch = decoders.setdefault(worker, codec.StreamDecoder()).decode(entry.data, worker)
            for kite, positions in zip(batch.kites, batch.positions, strict=True):
                points[kite] = positions.reshape(batch.header.rows, batch.header.kite_cols, 3)
        elif key.startswith(f"{keys.ROOT}/scene/") and entry.channel.kind == "put":
            kite = keys.parse_scene(key)
            imageries[kite] = codec.decode_scene_entry(entry.data, kite).imagery
    return states


def clear_points(kites: Kites, size: tuple[int, int]) -> dict[str, list[tuple[int, int]]]:
    """Each kite's inner points (an edge point may show the floor beside it) that no point of another
    kite nearer the camera covers, as pixels of the ``TOP_DOWN`` view on a canvas of ``size``."""
    projected = {kite: screen.project(points.reshape(-1, 3), TOP_DOWN, size) for kite, (_, points) in kites.items()}
    found = {}
    for kite, (_, points) in kites.items():
        pixels, depths = projected[kite]
        others = [projected[k] for k in kites if k != kite]
        other_pixels, other_depths = np.concatenate([p for p, _ in others]), np.concatenate([d for _, d in others])
        found[kite] = []
        for i in np.arange(len(pixels)).reshape(points.shape[:2])[1:-1].ravel():
            x, y = np.round(pixels[i]).astype(int)
            if not (2 <= x < size[0] - 2 and 2 <= y < size[1] - 2):
                continue
            nearer = other_depths < depths[i] + 0.3
            if not nearer.any() or np.min(np.linalg.norm(other_pixels[nearer] - pixels[i], axis=1)) >= CLEAR_PX:
                found[kite].append((x, y))
    return found


def evidence(image: np.ndarray, kites: Kites, clear: dict[str, list[tuple[int, int]]]) -> dict:
    """For each kite: (its clear points, those showing a colour of its imagery, those showing only another's)."""
    colours = sorted({c for name, _ in kites.values() for c in PALETTES[name]})
    masks = screen.hue_masks(image, colours)
    found = {}
    for kite, (name, _) in kites.items():
        own = [c for c in PALETTES[name] if c in masks]
        shows = foreign = 0
        for x, y in clear[kite]:
            around = (slice(y - 1, y + 2), slice(x - 1, x + 2))
            if any(masks[c][around].any() for c in own):
                shows += 1
            elif any(mask[around].any() for c, mask in masks.items() if c not in own):
                foreign += 1
        found[kite] = (len(clear[kite]), shows, foreign)
    return found


def shown(counts: tuple[int, int, int]) -> bool:
    clear, shows, foreign = counts
    return clear >= MIN_CLEAR and shows >= OWN * clear and shows >= OWN_OVER_FOREIGN * foreign


# -- the page -----------------------------------------------------------------------------------------------


def test_30_s_of_igrid_export_opens_from_its_folder_and_shows_the_twelve_kites_in_their_imagery(
    exported, recording, browser
):
    out, _ = exported
    assert sorted(p.name for p in out.iterdir()) == ["index.html"]
    context = browser.new_context(viewport={"width": screen.SIZE[0], "height": screen.SIZE[1]})
    try:
        page = context.new_page()
        tab = screen.Tab(context, page, "export")
        page.goto(f"{(out / 'index.html').as_uri()}?{QUERY}")
        page.wait_for_selector(TIME_FIELD, timeout=60000)
        box = page.evaluate("(() => { const r = document.querySelector('canvas').getBoundingClientRect();"
                            " return [r.x, r.y, r.width, r.height]; })()")  # fmt: skip
        assert box[:2] == [0, 0] and box[2] == screen.SIZE[0], f"the canvas is at {box}"
        size = (round(box[2]), round(box[3]))

        # Where to look: the first and the last frame (of one every 0.5 s) in which every kite has
        # points no other covers in this view (in the scene's wind the upwind tails blow over the others).
        times = [n / 2 for n in range(1, int(2 * (TO - FROM)))]
        states = recorded_kites(recording, [FROM + t for t in times])
        clear = [clear_points(kites, size) for kites in states]
        seen_whole = [i for i, points in enumerate(clear) if min(len(p) for p in points.values()) >= 2 * MIN_CLEAR]
        assert seen_whole, "in no frame of the export are all twelve kites apart from above: nothing to look at"
        for i in sorted({seen_whole[0], seen_whole[-1]}):
            kites = states[i]
            assert len(kites) == KITE_COUNT
            page.locator(TIME_FIELD).fill(f"{times[i] + 0.5 / FPS:.4f}")  # pauses the player at that frame
            deadline = time.monotonic() + 60.0
            while True:
                tab.dismiss_notices()
                image = tab.shot()[: size[1], : size[0]]
                seen = evidence(image, kites, clear[i])
                if all(shown(counts) for counts in seen.values()):
                    break
                assert time.monotonic() < deadline, (
                    f"at {times[i]} s the page does not show every kite in its imagery; (clear points, own "
                    f"colour, another imagery's) per kite: {seen}"
                )
                page.wait_for_timeout(500)
            # The check tells imageries apart: with each site's kites given the next site's imagery,
            # most kites fail it in the same picture.
            names = sorted({name for name, _ in kites.values()})
            swapped = {k: (names[(names.index(name) + 1) % len(names)], p) for k, (name, p) in kites.items()}
            passing = sum(shown(counts) for counts in evidence(image, swapped, clear[i]).values())
            assert passing <= KITE_COUNT // 2, f"{passing} kites pass with another site's imagery"
    finally:
        context.close()


def test_the_export_shows_its_progress_and_says_what_it_wrote(exported):
    out, done = exported
    lines = done.stderr.strip().splitlines()
    assert any(" of 900 frames " in line for line in lines), lines  # progress, every second
    assert "900 frames of 12 kites; compressing" in lines[-1], lines
    summary = done.stdout.strip().splitlines()
    assert len(summary) == 1 and "30.0 s at 30 fps (900 frames) of 12 kites" in summary[0], summary
    assert (out / "index.html").resolve().as_uri() in summary[0]
    size = (out / "index.html").stat().st_size
    assert 5e6 < size < 40e6, f"the page is {size / 1e6:.1f} MB"  # measured: 19.6 MB


# -- bad input ---------------------------------------------------------------------------------------------


def export(capsys, *args) -> tuple[int, list[str], str]:
    """`kites export ARGS` in this process: (its exit status, its stderr's lines, its stdout)."""
    try:
        status = main(["export", *(str(a) for a in args)])
    except SystemExit as e:  # argparse's error
        status = e.code
    printed = capsys.readouterr()
    return status, printed.err.strip().splitlines(), printed.out


def without_stream(path: Path) -> Path:
    writer = TapeWriter(path, FileInfo(started=time.time()))
    writer.add(Channel(keys.WIND), time.time_ns(), time.time_ns(), codec.encode_wind((1.0, 0.0, 0.0)))
    writer.close()
    return path


@pytest.mark.parametrize(
    ("case", "status", "says"),
    [
        ("missing", 1, "no such file"),
        ("not mcap", 1, "not an MCAP file"),
        ("no stream", 1, "holds no kite frames"),
        ("from past the end", 1, "is past the end of"),
        ("to before from", 2, "--to 5 must be after --from 10"),
        ("fps 0", 2, "argument --fps: must be 1 to 60 frames a second"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(capsys, tmp_path, recording, case, status, says):
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    args = {
        "missing": [tmp_path / "nothing.mcap"],
        "not mcap": [text],
        "no stream": [without_stream(tmp_path / "wind.mcap")],
        "from past the end": [recording, "--from", 100],
        "to before from": [recording, "--from", 10, "--to", 5],
        "fps 0": [recording, "--fps", 0],
    }[case]
    out = tmp_path / "made" / "show"
    got, lines, _ = export(capsys, *args, "--out", out)
    assert got == status, lines
    assert says in lines[-1] and lines[-1].startswith("kites export: "), lines
    if "error:" not in lines[-1]:  # argparse's line comes after its usage
        assert len(lines) == 1, lines
    assert not any("Traceback" in line for line in lines)
    assert not (tmp_path / "made").exists()


def test_an_existing_page_is_kept_without_force_and_a_recording_without_tokens_shows_its_streaming_kites(
    capsys, tmp_path, recording
):
    out = tmp_path / "show"
    out.mkdir()
    (out / "index.html").write_text("mine")
    got, lines, _ = export(capsys, recording, "--out", out, "--to", 2)
    assert (got, lines) == (1, [f"kites export: {out / 'index.html'} exists (--force to overwrite it)"])
    assert (out / "index.html").read_text() == "mine"

    # Recorded without kites/alive/**: every worker that streams counts as alive.
    tokenless = TapeWriter(tmp_path / "tokenless.mcap", FileInfo(started=time.time()))
    for entry in read(recording):
        if entry.channel.source != "liveliness":
            tokenless.add(entry.channel, entry.log_time, entry.publish_time, entry.data)
    tokenless.close()
    got, lines, printed = export(capsys, tmp_path / "tokenless.mcap", "--out", out, "--from", 1, "--to", 2, "--force",
                                 "--quiet")  # fmt: skip
    assert (got, lines) == (0, [])
    assert "1.0 s at 30 fps (30 frames) of 12 kites" in printed
    assert (out / "index.html").read_text().startswith("<!doctype html>")
