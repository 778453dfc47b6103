"""The block kernel's step in C with explicit vectors (verlet_block.c), built on first use.

Why C: numba (LLVM) vectorizes the block kernel only with every spring's force going through
memory (see kernels.py), so a step is bound by loads and stores. Written with explicit vectors,
a cache line's worth of kites keeps each point's position and force in registers, and float32
uses the CPU's 1/sqrt estimate and a Newton step. One C call does a whole block: the gather
from the flock, the steps, the blow-up check and the write-back (``kites_advance_block_*``);
numba's ``kernels.advance_native_blocks`` hands it the blocks in parallel through ctypes.
Measured through ``Flock.step``, float32, 512 kites of 250 points, interleaved in one process:
on an AVX-512 machine 0.71 us a kite step against numba's 1.10 on 2 threads (the sweeps alone
in C); on a Zen 2 (AVX2) 1.05 against 1.64 on 2 threads.

The library is compiled for this CPU (``-march=native``) with the system's C compiler (``$CC``,
else ``cc``) into ``$XDG_CACHE_HOME/kites/native`` (else ``~/.cache``), once per source,
compiler and CPU; the file is written under a temporary name and renamed, so processes that
start together may both compile but never load half a file. No compiler, a CPU without AVX2
and FMA, or ``KITES_NATIVE=0`` leaves the numba kernel in place: ``status()`` says which runs
and why.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import subprocess
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from kite.kernels import LANES

log = logging.getLogger(__name__)

HERE = Path(__file__).parent
SOURCES = (HERE / "verlet_block.c", HERE / "verlet_block.h")
FLAGS = ("-O3", "-march=native", "-std=gnu11", "-fPIC", "-shared")
COMPILE_TIMEOUT_S = 120
LAYOUT_NAMES = ("LANES", "P_H", "P_HALF_H", "P_WIND_K", "P_MU_D", "P_G", "P_WIND", "P_THIRD", "P_STRETCH", "P_SPEED")
PAGE = 4096
PLANE_SKEW = 832  # bytes: plane k of a block starts k * 832 past a 4 KB boundary (mod 4 KB)


@dataclass(frozen=True)
class Native:
    """The loaded library, or why there is none (``lib`` None, ``reason`` says)."""

    lib: ctypes.CDLL | None
    path: Path | None
    reason: str
    vector_lanes: int = 0  # float32 lanes a vector holds: 16 with AVX-512, 8 with AVX2

    def layout(self) -> dict[str, int]:
        """The constants the C source was compiled with, to check against kernels.py."""
        get = self.lib.kites_layout
        get.restype, get.argtypes = ctypes.c_int64, [ctypes.c_int64]
        return {name: int(get(i)) for i, name in enumerate(LAYOUT_NAMES)}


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
    key = hashlib.sha256()
    for part in [*(p.read_bytes() for p in SOURCES), " ".join(flags).encode(), version.encode(), _cpu_flags().encode()]:
        key.update(part)
        key.update(b"\0")
    out_dir = cache_dir or _cache_dir()
    target = out_dir / f"verlet_block-{key.hexdigest()[:20]}.so"
    if target.exists():
        return target
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=out_dir)
    os.close(fd)
    try:
        cmd = [cc, *flags, "-o", tmp, str(SOURCES[0])]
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
    return target


def load(path: Path) -> Native:
    lib = ctypes.CDLL(str(path))
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    for suffix in ("f32", "f64"):
        fn = getattr(lib, f"kites_advance_block_{suffix}")
        fn.restype = None
        fn.argtypes = [i64, ptr, ptr, ptr, ptr, i64, ptr, i64, ptr, ptr, i64, *[ptr] * 15]
        check = getattr(lib, f"kites_check_block_{suffix}")
        check.restype, check.argtypes = None, [i64, *[ptr] * 7]
    lib.kites_vector_lanes.restype = i64
    return Native(lib, path, f"compiled {path.name}", int(lib.kites_vector_lanes()))


@lru_cache(maxsize=1)
def status() -> Native:
    """The native library of this process, built or found once; ``lib`` None says why not."""
    if os.environ.get("KITES_NATIVE", "1") == "0":
        return Native(None, None, "KITES_NATIVE=0")
    try:
        native = load(build())
    except (RuntimeError, OSError) as e:
        log.warning("the native block kernel is not available, numba's runs instead: %s", e)
        return Native(None, None, str(e))
    return native


def block_step(dtype) -> ctypes._CFuncPtr | None:
    """The C function stepping one block in ``dtype`` (float32 or float64), or None."""
    native = status()
    if native.lib is None:
        return None
    return getattr(
        native.lib, "kites_advance_block_f32" if np.dtype(dtype) == np.float32 else "kites_advance_block_f64"
    )


def step_cost(n_points: int, n_springs: int, n_triangles: int, itemsize: int = 4, fast_rsqrt: bool = True):
    """(flops, bytes) of one verlet step of one kite in verlet_block.h, as its loops execute it.

    Per lane: per point, the update (13 flops, 4 loads and 5 stores a coordinate, and 3 loads
    of the position kept in registers); per spring, the force and its addition into both ends
    (19 flops and 1/|d|; 6 loads, 3 stores); per triangle, the wind and its addition into the
    two corners that are not the point in registers (51 flops and 1/|n|; 24 loads, 6 stores).
    2/|d| is 5 flops from the estimate and a Newton step (float32), else 2 (a square root and a
    division: float64). Counted like ``kernels.verlet_step_cost``; keep in step. The copies
    into and out of the block and the check, once a call, are not counted.
    """
    rlen = 5 if fast_rsqrt else 2
    flops = 39 * n_points + (19 + rlen) * n_springs + (51 + rlen) * n_triangles
    words = 30 * n_points + 9 * n_springs + 30 * n_triangles
    return flops, words * itemsize
