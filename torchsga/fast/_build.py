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
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path


def _module_at(name: str, path: Path):  # noqa: ANN202
    """The Python file ``path`` loaded as a module named ``name``, outside any package."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# the one atomic writer: setup.py loads this file by its path in pip's build environment, which has no
# torch (so no ``import torchsga``); this file then loads torchsga/_atomic.py by its path too
if __package__:
    from torchsga import _atomic
else:
    _atomic = _module_at("_torchsga_atomic", Path(__file__).resolve().parents[1] / "_atomic.py")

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
X86 = ("x86_64", "amd64", "i386", "i686", "x86")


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


def _run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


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
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(Path(tmp) / f"{name}.o", [cc, *BASE_FLAGS, *key, *defs, "-c", str(SOURCE), "-o",
                                           str(Path(tmp) / f"{name}.o")], required)
                for name, defs, required in _builds()]

        def compile_one(job: tuple[Path, list[str], bool]) -> str | None:
            obj, cmd, required = job
            try:
                _run(cmd)
            except subprocess.CalledProcessError:
                if required:
                    raise
                return None  # a compiler without that instruction set: the engine takes a narrower kernel
            return str(obj)

        with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
            objs = [o for o in pool.map(compile_one, jobs) if o is not None]
        tmp_out = Path(tmp) / out.name
        _run([cc, "-shared", "-pthread", *objs, "-o", str(tmp_out), "-lm"])
        place(tmp_out, out)


def place(src: Path, out: Path) -> None:
    """Copy ``src`` to ``out`` with torchsga's atomic writer (a temporary file beside it, fsynced,
    then a rename): a process that has loaded the old ``out``, or reads it meanwhile, never sees a
    half-written file; the temporary file is removed if the copy fails."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as fh:
        _atomic.write_with(out, lambda dst: shutil.copyfileobj(fh, dst))


def _open(path: Path) -> ctypes.CDLL:
    return ctypes.CDLL(str(path))


def _key_of(lib: ctypes.CDLL) -> str | None:
    try:
        fn = lib.torchsga_build_key
    except AttributeError:
        return None
    fn.restype = ctypes.c_char_p
    return fn().decode()


def _install_folders() -> list[Path]:
    """Where ``pip install`` put the library: this package (``pip install -e .``, or an installed
    copy), and the installed distribution's copy of it, which a script run from a source checkout
    after ``pip install .`` does not import (the checkout comes first on ``sys.path``)."""
    from importlib.metadata import distributions

    folders = [Path(__file__).parent]
    for dist in distributions(name="torchsga"):  # every one on sys.path (a checkout's egg-info among them)
        folder = Path(str(dist.locate_file("torchsga/fast")))
        if folder.is_dir() and all(folder.resolve() != f.resolve() for f in folders):
            folders.append(folder)
    return folders


def installed_library(folder: Path | None = None) -> tuple[ctypes.CDLL | None, str]:
    """The library ``pip install`` built into ``folder`` (default: :func:`_install_folders`), if it
    was built from this source with these flags: ``(library, "")``, else ``(None, why not)``."""
    folders = _install_folders() if folder is None else [Path(folder)]
    found = sorted(p for f in folders for p in f.glob(LIBRARY + "*") if p.suffix in (".so", ".dylib", ".pyd"))
    if not found:
        return None, f"no {LIBRARY} library built at install time in {' or '.join(map(str, folders))}"
    reasons = []
    for path in found:
        try:
            lib = _open(path)
        except OSError as e:
            reasons.append(f"{path.name} does not load ({e})")
            continue
        key = _key_of(lib)
        if key == build_key():
            return lib, ""
        reasons.append(f"{path.name} was built from another source or flags (key {key}, expected {build_key()})")
    return None, "; ".join(reasons)


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The kernel library: the one built at install time where it matches this source, else one
    compiled into :func:`cache_dir` (now, or by an earlier process), else ``None`` (the reason in
    :data:`load_error`). :data:`origin` says which: ``"installed"``, ``"cache"`` or ``"compiled"``."""
    global load_error, origin
    lib, why = installed_library()
    if lib is not None:
        load_error, origin = None, "installed"
        return lib
    cc = _compiler()
    if cc is None:
        load_error = f"no C compiler found (set CC), and {why}"
        return None
    key = hashlib.sha256(repr((build_key(), cc, platform.machine(), sys.platform)).encode()).hexdigest()[:16]
    path = cache_dir() / f"sga_crawler-{key}.so"
    try:
        origin = "cache"
        if not path.exists():
            compile_library(path, cc)
            origin = "compiled"
        lib = _open(path)
    except (RuntimeError, OSError) as e:
        load_error = str(e)[:600]
        return None
    load_error = None
    return lib


load_error: str | None = None
#: where :func:`load` found the library: "installed" (built by pip install), "cache" (compiled at an
#: earlier first use) or "compiled" (compiled by this process); None before a load
origin: str | None = None
