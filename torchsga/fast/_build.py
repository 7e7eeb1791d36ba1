"""Compile and load the fused C kernel (sga_crawler.c) with the system C compiler, once per machine.

The shared library is cached under ``$TORCHSGA_CACHE`` (default ``~/.cache/torchsga``), keyed by a
hash of the source, the flags and the platform. A compile builds six objects (two precisions,
each for the default target and, on x86, AVX2 and AVX-512): about 20 s on this 2-core machine
under load, against 8 s for the two objects before the SIMD builds. Where no compiler
works, :func:`load` returns ``None`` and the runner falls back to the general path. The engine
checks its ctypes structs against the layout the library exports (``torchsga_struct_layout_f32/_f64``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from functools import lru_cache
from pathlib import Path

__all__ = ["load", "cache_dir", "BuildError"]

SOURCE = Path(__file__).with_name("sga_crawler.c")
BASE_FLAGS = ["-O3", "-std=c99", "-fPIC", "-shared", "-ffp-contract=off", "-fno-math-errno"]
VARIANTS = {"f32": ["-DREAL=float", "-DREAL_BITS=32", "-DSUFFIX=_f32", "-DLANES=4"],
            "f64": ["-DREAL=double", "-DREAL_BITS=64", "-DSUFFIX=_f64", "-DLANES=2"]}
#: The SIMD SGA kernel again for wider x86 instruction sets (only it: -DSIMD_ONLY), as
#: sga_simd_crawler_run_f32_avx2 etc.; engine.py takes the widest the CPU runs. Lane counts (LANES
#: above: the compiler's default target, SSE2 on x86-64) chosen by measurement on an AVX-512 Xeon:
#: best where a lane's xoshiro state word sits in one or two registers.
#: Results do not depend on the choice: lanes never mix and nothing is fused (-ffp-contract=off).
SIMD_ISAS = {"avx2": (["-mavx2"], {"f32": 8, "f64": 4}),
             "avx512": (["-mavx512f", "-mavx512dq", "-mavx512vl", "-mavx512bw"], {"f32": 16, "f64": 8})}
X86 = ("x86_64", "amd64", "i386", "i686", "x86")


class BuildError(RuntimeError):
    pass


def cache_dir() -> Path:
    root = os.environ.get("TORCHSGA_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "torchsga")
    return Path(root)


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), sysconfig.get_config_var("CC"), "cc", "gcc", "clang"):
        if cand:
            exe = shutil.which(cand.split()[0])
            if exe:
                return exe
    return None


def _compile(cc: str, out: Path, openmp: bool) -> None:
    objs = []
    with tempfile.TemporaryDirectory() as tmp:
        builds = [(name, defs, True) for name, defs in VARIANTS.items()]
        if platform.machine().lower() in X86:
            for isa, (flags, lanes) in SIMD_ISAS.items():
                for name, defs in VARIANTS.items():
                    defs = [d for d in defs if not d.startswith(("-DSUFFIX=", "-DLANES="))]
                    builds.append((f"{name}_{isa}", [*defs, *flags, f"-DSUFFIX=_{name}_{isa}", f"-DLANES={lanes[name]}",
                                                     "-DSIMD_ONLY"], False))
        for name, defs, required in builds:
            obj = Path(tmp) / f"{name}.o"
            cmd = [cc, *BASE_FLAGS, *(["-fopenmp"] if openmp else []), *defs, "-c", str(SOURCE), "-o", str(obj)]
            cmd.remove("-shared")
            try:
                subprocess.run(cmd, check=True, capture_output=True, text=True)
            except subprocess.CalledProcessError:
                if required:
                    raise
                continue  # a compiler without that instruction set: the engine takes a narrower kernel
            objs.append(str(obj))
        tmp_out = Path(tmp) / out.name
        cmd = [cc, "-shared", *(["-fopenmp"] if openmp else []), *objs, "-o", str(tmp_out), "-lm"]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        staged = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        shutil.copyfile(tmp_out, staged)
        os.replace(staged, out)  # atomic: concurrent processes never see a half-written library


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel library, or ``None`` if it cannot be built here (reason in
    :data:`load_error`)."""
    global load_error
    cc = _compiler()
    if cc is None:
        load_error = "no C compiler found (set CC)"
        return None
    src = SOURCE.read_bytes()
    errors = []
    for openmp in (True, False):
        key = hashlib.sha256(
            src + repr((BASE_FLAGS, VARIANTS, SIMD_ISAS, openmp, cc, platform.machine(), sys.platform)).encode()).hexdigest()[:16]
        path = cache_dir() / f"sga_crawler-{key}{'-omp' if openmp else ''}.so"
        try:
            if not path.exists():
                _compile(cc, path, openmp)
            lib = ctypes.CDLL(str(path))
            lib.torchsga_openmp = openmp
            load_error = None
            return lib
        except (subprocess.CalledProcessError, OSError) as e:
            errors.append(getattr(e, "stderr", None) or str(e))
    load_error = "could not build the fused kernel: " + " | ".join(str(e).strip()[:300] for e in errors)
    return None


load_error: str | None = None
