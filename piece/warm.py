"""`kites warm`: compile (or load) the kernels a piece runs, once, and say how long it took.

The physics kernels are compiled by numba and kept in its cache beside the sources, and the
fast tier's C library is built into ~/.cache/kites/native; a first start without them spends
about two minutes compiling, in every worker at once. ``./kites`` runs this right after it
installs the package, so that the first `kites up` starts in seconds, and `kites up` runs it
before starting its workers, so that on a cold cache the kernels compile once, in one process,
with progress shown, instead of in every worker.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

DTYPES = ("float32", "float64")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--dtype", action="append", choices=DTYPES, help="the precision to compile for (default float32, the scenes')"
    )


def warm(dtypes=("float32",), say=print) -> float:
    """Compile what a worker of each dtype and the codec run; returns the seconds it took."""
    from kite import codec, native
    from kite.flock import compile_kernels
    from sim.view import sweep
    from viewer.link import LinkStats

    start = time.monotonic()
    native_status = native.status()
    say(f"the fast tier: {native_status.reason}")
    for dtype in dtypes:
        t0 = time.monotonic()
        ran = compile_kernels(np.dtype(dtype))
        say(f"the physics kernels ({dtype}: {', '.join(ran)}) in {time.monotonic() - t0:.0f} s")
    t0 = time.monotonic()
    x = np.zeros((2, 3, 6), np.float32)
    sweep(x, x.copy(), np.empty(2), np.empty((2, 3)), np.empty(2), True)  # the worker's types (sim.frames)
    frame = codec.encode_frame("warm", "warm", 0, 0.0, 0.0, 2, 3, np.zeros((6, 3)))
    codec.decode_frame(frame)
    encoder, decoder = codec.StreamEncoder("warm", 2, 3), codec.StreamDecoder()  # the stream, both ends
    for seq in range(2):  # a key frame, then one coded against it
        (batch,) = encoder.encode(np.zeros((1, 6, 3), np.float32), np.arange(1), ["warm"], [seq], 0.0, 0.0, None)
        decoder.decode(batch)
    link = LinkStats()  # the viewer's HUD statistics
    link.record(0, 0.0, 0.0)
    link.summary(0.0)
    say(f"the frame codec, the stream, the worker's view and the HUD's statistics in {time.monotonic() - t0:.0f} s")
    return time.monotonic() - start


def run(args: argparse.Namespace) -> int:
    print("kites warm: compiling the kernels (a first time takes a minute or two; later, seconds)", flush=True)
    seconds = warm(tuple(args.dtype or ("float32",)), lambda line: print(f"kites warm: {line}", flush=True))
    print(f"kites warm: done in {seconds:.0f} s", file=sys.stdout, flush=True)
    return 0
