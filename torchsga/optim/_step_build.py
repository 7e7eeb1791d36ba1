"""Build and load the library of :class:`~torchsga.SGAOptimizer`'s fused CPU step (_sga_step.c).

``pip install .`` and ``pip install -e .`` compile it into this package (``setup.py`` calls
:func:`compile_library`; named ``_sga_step_lib`` plus the interpreter's extension suffix), as they
compile the crawler kernel (torchsga/fast/_build.py), with the machinery both share
(:mod:`torchsga._native`): :func:`load` takes that library where it was built from this source with
these flags, else compiles one into ``$TORCHSGA_CACHE`` at first use (one object, well under a
second), else returns ``None`` and the optimizer runs its torch path (:data:`load_error` says why).

The source is compiled with ``-ffp-contract=off`` (the only fused multiply-add is the explicit
``fma()`` that mirrors torch's ``add_(alpha=)``) and ``-Wall -Werror``; its loops carry their own
target (AVX2 and FMA, chosen at run time), so the object itself runs on any x86-64 CPU.

Like _build.py, this module imports only the standard library and torchsga/_native.py, which
setup.py loads by their paths in pip's build environment (no torch there).
"""

from __future__ import annotations

import ctypes
import hashlib
import subprocess
from functools import lru_cache
from pathlib import Path

if __package__:
    import torchsga._native as _native
else:
    import importlib.util as _util

    _spec = _util.spec_from_file_location("_torchsga_native", Path(__file__).resolve().parents[1] / "_native.py")
    _native = _util.module_from_spec(_spec)
    _spec.loader.exec_module(_native)

__all__ = ["load", "compile_library", "build_key", "installed_library"]

SOURCE = Path(__file__).with_name("_sga_step.c")
#: the library ``pip install`` builds into this package is named LIBRARY + the extension suffix
LIBRARY = "_sga_step_lib"
FLAGS = ["-O3", "-std=c11", "-fPIC", "-ffp-contract=off", "-fno-math-errno", "-Wall", "-Werror"]


def build_key() -> str:
    """A key of the source and flags; a library reports the key it was built with, and :func:`load`
    takes one only where that equals this."""
    return hashlib.sha256(SOURCE.read_bytes() + repr(FLAGS).encode()).hexdigest()[:16]


def compile_library(out: Path, cc: str | None = None) -> None:
    """Compile the library to ``out`` (written atomically). Raises ``RuntimeError`` with the
    compiler's message when it fails."""
    cc = cc or _native.compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    try:
        _native.link_objects(cc, [("sga_step", [*FLAGS, f'-DTORCHSGA_BUILD_KEY="{build_key()}"', str(SOURCE)], True)],
                             Path(out))
    except (subprocess.CalledProcessError, OSError) as e:
        raise RuntimeError("could not build the fused optimizer step: "
                           + (getattr(e, "stderr", None) or str(e)).strip()[:2000]) from None


def installed_library(folder: Path | None = None) -> tuple[ctypes.CDLL | None, str]:
    """The library ``pip install`` built into ``folder`` (default: this package, and the installed
    distribution's copy of it), if it was built from this source with these flags: ``(library, "")``,
    else ``(None, why not)``."""
    folders = _native.install_folders(Path(__file__).parent, "torchsga/optim") if folder is None else [Path(folder)]
    return _native.installed_library(LIBRARY, build_key(), folders)


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The library: the one built at install time where it matches this source, else one compiled
    into the cache (now, or by an earlier process), else ``None`` (the reason in :data:`load_error`).
    :data:`origin`: ``"installed"``, ``"cache"`` or ``"compiled"``."""
    global load_error, origin
    lib, load_error, origin = _native.load_library(
        installed_library, _native.compiler, lambda path, cc: compile_library(path, cc),
        lambda cc: _native.cache_dir() / f"sga_step-{_native.cache_key(build_key(), cc)}.so")
    return lib


load_error: str | None = None
#: where :func:`load` found the library (None before a load)
origin: str | None = None
