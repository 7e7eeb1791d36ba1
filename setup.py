"""The install-time build of the C libraries; everything else about the package is in pyproject.toml.

``pip install .`` and ``pip install -e .`` compile two shared libraries (loaded with ctypes, not
imported), each with the flags and steps of its own build module, the one place that knows them:

* torchsga/fast/sga_crawler.c into torchsga/fast/_sga_crawler_lib<extension suffix>, the fused
  crawler kernel (torchsga/fast/_build.py);
* torchsga/optim/_sga_step.c into torchsga/optim/_sga_step_lib<extension suffix>, the fused CPU
  step of SGAOptimizer (torchsga/optim/_step_build.py).

Where no compiler works the install goes on without them: each is compiled at first use, or the
general path (the torch path of the optimizer) runs.
"""

import importlib.util
from pathlib import Path

from setuptools import Extension, find_packages, setup
from setuptools.command.build_ext import build_ext
from setuptools.errors import CompileError

HERE = Path(__file__).resolve().parent


def _module(name: str, *path: str):
    """A build module of torchsga (its path under torchsga/), without importing torchsga (which needs torch)."""
    spec = importlib.util.spec_from_file_location(name, HERE.joinpath("torchsga", *path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _kernel_build():
    """torchsga/fast/_build.py as a module."""
    return _module("_torchsga_kernel_build", "fast", "_build.py")


def _step_build():
    """torchsga/optim/_step_build.py as a module."""
    return _module("_torchsga_step_build", "optim", "_step_build.py")


#: extension name -> (the build module, what it builds, what runs without it)
LIBRARIES = {
    f"torchsga.fast.{_kernel_build().LIBRARY}": (_kernel_build, "the fused kernel", "the general path runs"),
    f"torchsga.optim.{_step_build().LIBRARY}": (_step_build, "the fused optimizer step",
                                                "SGAOptimizer runs its torch path"),
}


class BuildKernel(build_ext):
    """build_ext for the C libraries: plain shared libraries, each built by its module's compile_library."""

    def build_extension(self, ext: Extension) -> None:
        module, what, fallback = LIBRARIES[ext.name]
        out = Path(self.get_ext_fullpath(ext.name))
        try:
            module().compile_library(out)
        except RuntimeError as e:  # optional: setuptools warns and the install goes on
            raise CompileError(f"torchsga: {what} was not built at install time ({e}); it will be "
                               f"compiled at first use, or {fallback}") from e
        print(f"torchsga: built {what} {out.name}")

    def copy_file(self, infile, outfile, *args, **kwargs):
        """The built library into the source tree (pip install -e) by an atomic rename, never by
        writing over the file a running process may have loaded."""
        _kernel_build().place(Path(infile), Path(outfile))
        return outfile, True


# torchsga.envs lives in the repository's top-level envs/ folder (the product's layout) but installs
# inside torchsga, so that no import of the library can resolve to a user's own package named envs.
PACKAGES = [*find_packages(include=["torchsga", "torchsga.*"]), "torchsga.envs"]

setup(packages=PACKAGES, package_dir={"torchsga.envs": "envs"},
      ext_modules=[Extension(f"torchsga.fast.{_kernel_build().LIBRARY}", sources=["torchsga/fast/sga_crawler.c"],
                             optional=True),
                   Extension(f"torchsga.optim.{_step_build().LIBRARY}", sources=["torchsga/optim/_sga_step.c"],
                             optional=True)],
      cmdclass={"build_ext": BuildKernel})
