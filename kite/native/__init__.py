"""The fast tier: velocity Verlet for blocks of kites in C with explicit vectors, built on first use.

One C call does a whole block of ``model.LANES`` kites: the gather from the flock, the steps,
the blow-up check and the write-back (``kites_advance_block_*``); ``kernels.advance_blocks``
hands it the blocks in parallel through ctypes. It takes a pointer to ``struct params`` (the
params array itself) and one to ``struct geometry`` (``model.BlockGeometry``), both declared
from kite/model.py's tables through the ``model.h`` this module writes beside the build; when
the library loads, the offsets it reports are checked against the tables.

The library is compiled for this CPU (``-march=native``) with the system's C compiler (``$CC``,
else ``cc``) into ``$XDG_CACHE_HOME/kites/native`` (else ``~/.cache``), once per source,
model, flags, compiler and CPU; the file is written under a temporary name and renamed, so
processes that start together may both compile but never load half a file. It is built here
rather than when the package installs because it is built for the CPU it runs on, and the
machines a checkout runs on change (one session's had AVX-512, the next's only AVX2: an
AVX-512 build dies there with an illegal instruction). No compiler, a CPU without AVX2 and
FMA, or ``KITES_NATIVE=0`` leaves every kite to the reference tier, one kite at a time:
``status()`` says which runs and why, in one logged line.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from kite import model
from kite.model import LANES

log = logging.getLogger(__name__)

HERE = Path(__file__).parent
SOURCES = (HERE / "verlet_block.c", HERE / "verlet_block.h", HERE / "forces.h")
FLAGS = ("-O3", "-march=native", "-std=gnu11", "-fPIC", "-shared")
COMPILE_TIMEOUT_S = 120
PAGE = 4096
PLANE_SKEW = 832  # bytes: plane k of a block starts k * 832 past a 4 KB boundary (mod 4 KB)


@dataclass(frozen=True)
class Native:
    """The loaded library, or why there is none (``lib`` None, ``reason`` says)."""

    lib: ctypes.CDLL | None
    path: Path | None
    reason: str
    vector_lanes: int = 0  # float32 lanes a vector holds: 16 with AVX-512, 8 with AVX2

    def layout(self, suffix: str = "f32") -> dict[str, list[int] | int]:
        """The structs' layout the library was compiled with: each param's offset in reals, each
        geometry field's in bytes, and their sizes (``kites_layout_*``)."""
        get = getattr(self.lib, f"kites_layout_{suffix}")
        return {
            "params": [int(get(0, i)) for i in range(len(model.PARAMS))],
            "geometry": [int(get(1, i)) for i in range(len(model.BLOCK_FIELDS))],
            "params_size": int(get(2, 0)),
            "geometry_size": int(get(3, 0)),
        }


def expected_layout() -> dict[str, list[int] | int]:
    """The layout kite/model.py's tables give the structs (``Native.layout`` must equal it)."""
    record = model.BLOCK_RECORD
    return {
        "params": model.param_offsets(),
        "geometry": [record.fields[name][1] for name in model.BLOCK_FIELDS],
        "params_size": model.N_PARAMS,
        "geometry_size": record.itemsize,
    }


def work_planes(blocks: int, n_points: int, dtype) -> np.ndarray:
    """Zeroed work areas for the C block step: (blocks, 5, n_points, 3, LANES) of ``dtype``, each
    plane on a 64-byte boundary and the five planes of a block at different offsets modulo
    4 KB (``PLANE_SKEW``; a strided view, not contiguous across planes).

    A contiguous area puts the planes' rows at offsets that are equal, or a multiple of
    256 bytes apart, modulo 4 KB, and then a load of one plane waits on a store to another
    (4K aliasing): measured on a Zen 2 through ``Flock.step``, 512 kites, 2 threads,
    1.74 us a kite step contiguous against 1.39 with these planes. Offsets that are
    multiples of 256 bytes were as slow as none; odd multiples of 64 bytes all as fast.
    """
    itemsize = np.dtype(dtype).itemsize
    plane = n_points * 3 * LANES * itemsize
    plane_stride = -(-plane // PAGE) * PAGE + PLANE_SKEW
    block_stride = -(-(5 * plane_stride) // PAGE) * PAGE
    raw = np.zeros(max(1, blocks) * block_stride + PAGE, np.uint8)
    start = -raw.ctypes.data % PAGE
    base = raw[start : start + max(1, blocks) * block_stride].view(dtype)
    row = LANES * itemsize
    return np.lib.stride_tricks.as_strided(
        base, shape=(blocks, 5, n_points, 3, LANES), strides=(block_stride, plane_stride, 3 * row, row, itemsize)
    )


def plane_addresses(work: np.ndarray) -> np.ndarray:
    """(B, 5) uint64: the address of each block's five planes in ``work`` (``work_planes``),
    what ``kites_advance_block`` takes as ``work``."""
    return np.array([[work[b, k].ctypes.data for k in range(5)] for b in range(len(work))], np.uint64).reshape(-1, 5)


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "kites" / "native"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return ""


def build(extra_flags: tuple[str, ...] = (), cache_dir: Path | None = None) -> Path:
    """The compiled library for this machine, compiling it if the cache lacks it.

    Raises RuntimeError naming the compiler and its first lines of errors if it fails.
    """
    cc = os.environ.get("CC", "cc")
    flags = FLAGS + tuple(extra_flags)
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired) as e:
        raise RuntimeError(f"no C compiler {cc!r} ({e})") from e
    header = model.c_header()
    key = hashlib.sha256()
    parts = [*(p.read_bytes() for p in SOURCES), header.encode(), " ".join(flags).encode(), version.encode()]
    for part in [*parts, _cpu_flags().encode()]:
        key.update(part)
        key.update(b"\0")
    out_dir = cache_dir or _cache_dir()
    target = out_dir / f"verlet_block-{key.hexdigest()[:20]}.so"
    if target.exists():
        return target
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=out_dir)
    os.close(fd)
    include = tempfile.mkdtemp(prefix=".model-", dir=out_dir)
    try:
        (Path(include) / "model.h").write_text(header)
        cmd = [cc, *flags, f"-I{include}", "-o", tmp, str(SOURCES[0])]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
        if done.returncode != 0:
            errors = "\n".join(done.stderr.strip().splitlines()[:6])
            raise RuntimeError(f"{' '.join(cmd)} failed (exit {done.returncode}):\n{errors}")
        os.replace(tmp, target)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"{cc} took more than {COMPILE_TIMEOUT_S} s") from e
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        shutil.rmtree(include, ignore_errors=True)
    return target


def load(path: Path) -> Native:
    """The library at ``path``, its functions typed; ``lib`` None if its structs' layout is not
    the one kite/model.py's tables give (a build from other sources)."""
    lib = ctypes.CDLL(str(path))
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    for suffix in ("f32", "f64"):
        # (params, geometry, flock, work, kites, used, n_steps, ok)
        fn = getattr(lib, f"kites_advance_block_{suffix}")
        fn.restype, fn.argtypes = None, [ptr, ptr, ptr, ptr, ptr, i64, i64, ptr]
        check = getattr(lib, f"kites_check_block_{suffix}")  # (params, geometry, x, u, ok)
        check.restype, check.argtypes = None, [ptr] * 5
        layout = getattr(lib, f"kites_layout_{suffix}")
        layout.restype, layout.argtypes = i64, [i64, i64]
    lib.kites_vector_lanes.restype = i64
    native = Native(lib, path, f"compiled {path.name}", int(lib.kites_vector_lanes()))
    want = expected_layout()
    for suffix in ("f32", "f64"):
        got = native.layout(suffix)
        if got != want:
            wrong = [name for name in want if got[name] != want[name]]
            return Native(None, path, f"{path.name}: its {suffix} structs' layout is not kite/model.py's ({wrong})")
    return native


@lru_cache(maxsize=1)
def status() -> Native:
    """The native library of this process, built or found once; ``lib`` None says why not."""
    if os.environ.get("KITES_NATIVE", "1") == "0":
        native = Native(None, None, "KITES_NATIVE=0")
    else:
        try:
            native = load(build())
        except (RuntimeError, OSError) as e:
            native = Native(None, None, str(e))
    if native.lib is None:
        log.warning("the fast tier (kite/native) is not available, kites step one at a time: %s", native.reason)
    return native


def block_step(dtype) -> ctypes._CFuncPtr | None:
    """The C function stepping one block in ``dtype`` (float32 or float64), or None."""
    native = status()
    if native.lib is None:
        return None
    return getattr(
        native.lib, "kites_advance_block_f32" if np.dtype(dtype) == np.float32 else "kites_advance_block_f64"
    )
