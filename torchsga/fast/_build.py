"""Build and load the fused C kernel (sga_crawler.c): at install time, or on first use where that
build is missing.

``pip install .`` and ``pip install -e .`` compile the shared library into this package
(``setup.py`` calls :func:`compile_library`, named ``_sga_crawler_lib`` plus the interpreter's
extension suffix). :func:`load` takes that library when it was built from this very source with
these flags (the library carries a key of both, :func:`build_key`); otherwise (no compiler at
install time, or a source edited since) it compiles one into ``$TORCHSGA_CACHE`` (default
``~/.cache/torchsga``) on first use, keyed by the source, the flags, the compiler and the
platform. Where no compiler works, :func:`load` returns ``None`` and the runner falls back to the
general path.

A build compiles eight objects (two precisions; each for the compiler's default target, with one
lane, and on x86 for AVX2 and AVX-512), in parallel, with ``-Wall -Werror``, and links them into
one library. The kernels start their own threads (POSIX threads, joined at the end of each call:
no thread ever spins waiting), so the library needs no OpenMP runtime.
"""

from __future__ import annotations

import ctypes
import hashlib
import platform
import subprocess
from functools import lru_cache
from pathlib import Path

# the machinery shared with the optimizer's fused step (compiler, keys, atomic placement, the cache):
# setup.py loads this file by its path in pip's build environment, which has no torch (so no
# ``import torchsga``); this file then loads torchsga/_native.py by its path too
if __package__:
    import torchsga._native as _native
else:
    import importlib.util as _util

    _spec = _util.spec_from_file_location("_torchsga_native", Path(__file__).resolve().parents[1] / "_native.py")
    _native = _util.module_from_spec(_spec)
    _spec.loader.exec_module(_native)

__all__ = ["load", "cache_dir", "compile_library", "build_key", "installed_library", "place"]

SOURCE = Path(__file__).with_name("sga_crawler.c")
#: the library ``pip install`` builds into this package is named LIBRARY + the extension suffix
LIBRARY = "_sga_crawler_lib"
BASE_FLAGS = ["-O3", "-std=c11", "-fPIC", "-pthread", "-ffp-contract=off", "-fno-math-errno", "-Wall", "-Werror",
              "-Wno-psabi"]  # psabi: a note that wide vectors change the ABI of calls between objects; these are static
VARIANTS = {"f32": ["-DREAL=float", "-DREAL_BITS=32"], "f64": ["-DREAL=double", "-DREAL_BITS=64"]}
#: The builds of each precision: (name, extra flags, lanes per precision, required). "" is the full
#: build (the compiler's default target: SSE2 on x86-64, with the CPU probe and the struct layouts);
#: the others hold only the kernels (-DSIMD_ONLY) as sga_simd_crawler_run_f32_<name>,
#: q_crawler_run_f32_<name> etc.: "one" with a single lane (simd=False), "avx2" and "avx512" for
#: wider x86 instruction sets, of which engine.py takes the widest the CPU runs. Lane counts chosen by measurement on an AVX-512 Xeon:
#: best where a lane's xoshiro state word sits in one or two registers. Results do not depend on
#: the choice: lanes never mix and nothing is fused (-ffp-contract=off).
BUILDS = [("", [], {"f32": 4, "f64": 2}, True), ("one", [], {"f32": 1, "f64": 1}, True)]
X86_BUILDS = [("avx2", ["-mavx2"], {"f32": 8, "f64": 4}, False),
              ("avx512", ["-mavx512f", "-mavx512dq", "-mavx512vl", "-mavx512bw"], {"f32": 16, "f64": 8}, False)]
X86 = _native.X86
cache_dir = _native.cache_dir
_compiler = _native.compiler
place = _native.place
_open = _native.open_library
_key_of = _native.key_of


def _builds() -> list[tuple[str, list[str], bool]]:
    """Every object to compile: (name, flags, required)."""
    builds = BUILDS + (X86_BUILDS if platform.machine().lower() in X86 else [])
    out = []
    for name, flags, lanes, required in builds:
        for prec, defs in VARIANTS.items():
            suffix = f"_{prec}_{name}" if name else f"_{prec}"
            out.append((suffix[1:], [*defs, *flags, f"-DSUFFIX={suffix}", f"-DLANES={lanes[prec]}",
                                     *(["-DSIMD_ONLY"] if name else [])], required))
    return out


def build_key() -> str:
    """A key of the kernel's source and build flags (not the compiler or the machine): a library
    reports the key it was built with (``torchsga_build_key``), and :func:`load` uses one only
    where that equals this."""
    return hashlib.sha256(SOURCE.read_bytes() + repr((BASE_FLAGS, VARIANTS, BUILDS, X86_BUILDS)).encode()).hexdigest()[:16]


def compile_library(out: Path, cc: str | None = None) -> None:
    """Compile the kernel library to ``out`` (written atomically: a concurrent process never sees a
    half-written file). Raises ``RuntimeError`` with the compiler's message when it fails."""
    cc = cc or _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    try:
        _compile(cc, Path(out))
    except (subprocess.CalledProcessError, OSError) as e:
        raise RuntimeError("could not build the fused kernel: "
                           + (getattr(e, "stderr", None) or str(e)).strip()[:2000]) from None


def _compile(cc: str, out: Path) -> None:
    key = [f'-DTORCHSGA_BUILD_KEY="{build_key()}"']
    _native.link_objects(cc, [(name, [*BASE_FLAGS, *key, *defs, str(SOURCE)], required)
                              for name, defs, required in _builds()], Path(out))


def installed_library(folder: Path | None = None) -> tuple[ctypes.CDLL | None, str]:
    """The library ``pip install`` built into ``folder`` (default: this package, and the installed
    distribution's copy of it), if it was built from this source with these flags: ``(library, "")``,
    else ``(None, why not)``."""
    folders = _native.install_folders(Path(__file__).parent, "torchsga/fast") if folder is None else [Path(folder)]
    return _native.installed_library(LIBRARY, build_key(), folders)


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The kernel library: the one built at install time where it matches this source, else one
    compiled into :func:`cache_dir` (now, or by an earlier process), else ``None`` (the reason in
    :data:`load_error`). :data:`origin` says which: ``"installed"``, ``"cache"`` or ``"compiled"``."""
    global load_error, origin
    lib, load_error, origin = _native.load_library(
        installed_library, _compiler, lambda path, cc: compile_library(path, cc),
        lambda cc: cache_dir() / f"sga_crawler-{_native.cache_key(build_key(), cc)}.so")
    return lib


load_error: str | None = None
#: where :func:`load` found the library: "installed" (built by pip install), "cache" (compiled at an
#: earlier first use) or "compiled" (compiled by this process); None before a load
origin: str | None = None
