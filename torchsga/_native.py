"""Build and load torchsga's C libraries (shared libraries loaded with ctypes, not imported): the
machinery that the crawler kernel (torchsga/fast/_build.py) and the optimizer's fused step
(torchsga/optim/_step_build.py) share.

Each library is compiled when the package is installed (``setup.py`` calls the library's own
``compile_library``) into its package folder, and carries a key of its source and flags (the C
function ``torchsga_build_key``): :func:`installed_library` takes a library only where that key is
the current one. Where there is none (no compiler at install time, or a source edited since an
editable install), :func:`load_library` compiles one into :func:`cache_dir` (``$TORCHSGA_CACHE``,
default ``~/.cache/torchsga``) at first use, named by a key of the source, the flags, the
compiler and the platform (:func:`cache_key`), and written atomically (:func:`place`): two
processes that compile at once each write whole files, and the last rename wins.

This module imports only the standard library: setup.py loads it by its path in pip's build
environment, which has no torch (and so no ``import torchsga``); it then loads torchsga/_atomic.py
by its path too.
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
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def module_at(name: str, path: Path):  # noqa: ANN201
    """The Python file ``path`` loaded as a module named ``name``, outside any package."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# the one atomic writer (see the module docstring for why it may be loaded by its path)
if __package__:
    import torchsga._atomic as _atomic
else:
    _atomic = module_at("_torchsga_atomic", Path(__file__).resolve().with_name("_atomic.py"))

__all__ = ["cache_dir", "compiler", "cache_key", "place", "open_library", "key_of", "install_folders",
           "installed_library", "link_objects", "load_library", "module_at", "X86"]

#: platform.machine() of the x86 CPUs (lower-cased)
X86 = ("x86_64", "amd64", "i386", "i686", "x86")
#: the suffixes of a shared library
_SUFFIXES = (".so", ".dylib", ".pyd")


def cache_dir() -> Path:
    """Where libraries compiled at first use go: ``$TORCHSGA_CACHE``, else ``$XDG_CACHE_HOME/torchsga``,
    else ``~/.cache/torchsga``."""
    root = os.environ.get("TORCHSGA_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "torchsga")
    return Path(root)


def compiler() -> str | None:
    """The C compiler: ``$CC``, Python's own, ``cc``, ``gcc`` or ``clang``, the first found; None if none."""
    for cand in (os.environ.get("CC"), sysconfig.get_config_var("CC"), "cc", "gcc", "clang"):
        if cand:
            exe = shutil.which(cand.split()[0])
            if exe:
                return exe
    return None


def cache_key(build_key: str, cc: str) -> str:
    """The name of a first-use build in the cache: its source-and-flags key, the compiler, the platform."""
    return hashlib.sha256(repr((build_key, cc, platform.machine(), sys.platform)).encode()).hexdigest()[:16]


def place(src: Path, out: Path) -> None:
    """Copy ``src`` to ``out`` with torchsga's atomic writer (a temporary file beside it, fsynced,
    then a rename): a process that has loaded the old ``out``, or reads it meanwhile, never sees a
    half-written file; the temporary file is removed if the copy fails."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as fh:
        _atomic.write_with(out, lambda dst: shutil.copyfileobj(fh, dst))


def open_library(path: Path) -> ctypes.CDLL:
    return ctypes.CDLL(str(path))


def key_of(lib: ctypes.CDLL) -> str | None:
    """The build key a library reports (its ``torchsga_build_key``), None where it has none."""
    try:
        fn = lib.torchsga_build_key
    except AttributeError:
        return None
    fn.restype = ctypes.c_char_p
    return fn().decode()


def install_folders(here: Path, subpackage: str) -> list[Path]:
    """Where ``pip install`` put a library of the package folder ``here`` (``subpackage``, e.g.
    ``"torchsga/fast"``, is its path in the distribution): ``here`` (``pip install -e .``, or an
    installed copy), and the installed distribution's copy of it, which a script run from a source
    checkout after ``pip install .`` does not import (the checkout comes first on ``sys.path``)."""
    from importlib.metadata import distributions

    folders = [Path(here)]
    for dist in distributions(name="torchsga"):  # every one on sys.path (a checkout's egg-info among them)
        folder = Path(str(dist.locate_file(subpackage)))
        if folder.is_dir() and all(folder.resolve() != f.resolve() for f in folders):
            folders.append(folder)
    return folders


def installed_library(library: str, key: str, folders: Sequence[Path]) -> tuple[ctypes.CDLL | None, str]:
    """The library named ``library`` (plus an extension suffix) in one of ``folders`` whose build key
    is ``key``: ``(library, "")``, else ``(None, why not)``."""
    found = sorted(p for f in folders for p in Path(f).glob(library + "*") if p.suffix in _SUFFIXES)
    if not found:
        return None, f"no {library} library built at install time in {' or '.join(map(str, folders))}"
    reasons = []
    for path in found:
        try:
            lib = open_library(path)
        except OSError as e:
            reasons.append(f"{path.name} does not load ({e})")
            continue
        got = key_of(lib)
        if got == key:
            return lib, ""
        reasons.append(f"{path.name} was built from another source or flags (key {got}, expected {key})")
    return None, "; ".join(reasons)


def _run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def link_objects(cc: str, jobs: Sequence[tuple[str, list[str], bool]], out: Path) -> None:
    """Compile the objects ``jobs`` (each ``(name, compiler arguments before -c <source> -o <object>,
    required)``; the arguments end with the source), in parallel, and link them into the shared
    library ``out``, placed atomically. An object that is not required and fails to compile (a
    compiler without that instruction set) is left out. Raises ``subprocess.CalledProcessError`` or
    ``OSError`` where a required step fails."""
    with tempfile.TemporaryDirectory() as tmp:
        def compile_one(job: tuple[str, list[str], bool]) -> str | None:
            name, args, required = job
            obj = str(Path(tmp) / f"{name}.o")
            try:
                _run([cc, *args[:-1], "-c", args[-1], "-o", obj])
            except subprocess.CalledProcessError:
                if required:
                    raise
                return None
            return obj

        with ThreadPoolExecutor(max_workers=max(1, min(len(jobs), os.cpu_count() or 1))) as pool:
            objs = [o for o in pool.map(compile_one, jobs) if o is not None]
        tmp_out = Path(tmp) / Path(out).name
        _run([cc, "-shared", "-pthread", *objs, "-o", str(tmp_out), "-lm"])
        place(tmp_out, Path(out))


def load_library(installed: Callable[[], tuple[ctypes.CDLL | None, str]], find_compiler: Callable[[], str | None],
                 compile_to: Callable[[Path, str], None], cached_path: Callable[[str], Path]
                 ) -> tuple[ctypes.CDLL | None, str | None, str | None]:
    """A library: ``installed()``'s where it has one, else the one at ``cached_path(cc)`` (compiled
    there now by ``compile_to(path, cc)`` where it is missing), else none. Returns ``(library,
    error, origin)``: origin ``"installed"``, ``"cache"`` (compiled by an earlier process) or
    ``"compiled"``; error the reason where there is no library."""
    lib, why = installed()
    if lib is not None:
        return lib, None, "installed"
    cc = find_compiler()
    if cc is None:
        return None, f"no C compiler found (set CC), and {why}", None
    path = cached_path(cc)
    origin = "cache"
    try:
        if not path.exists():
            compile_to(path, cc)
            origin = "compiled"
        lib = open_library(path)
    except (RuntimeError, OSError) as e:
        return None, str(e)[:600], origin
    return lib, None, origin
