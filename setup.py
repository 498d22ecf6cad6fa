"""Builds zflock's compiled kernels (zflock/core/_kernels.pyx) with the package; the rest of
the metadata is in pyproject.toml.

    python -m pip install -e .        # or, in a source tree: python setup.py build_ext --inplace

The extension is optional: without a C compiler (or Cython) the build prints a warning
and zflock runs on its Python/numpy forms of the same functions (zflock/core/kernels.py
says which; ``python -m zflock.core.kernels`` reports what this install uses).  With
``ZFLOCK_REQUIRE_KERNELS=1`` a build that cannot compile them fails instead (CI).
Floating point is kept exact: no fast-math, no FMA contraction, so the compiled
follower step equals the Python one bit for bit.
"""
import hashlib
import os
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
SOURCE = Path("zflock") / "core" / "_kernels.pyx"
REQUIRED = os.environ.get("ZFLOCK_REQUIRE_KERNELS") == "1"


def _skip(why: str) -> None:
    if REQUIRED:
        raise SystemExit(f"error: zflock's compiled kernels cannot be built: {why}")
    print(f"warning: zflock is installed without its compiled kernels ({why}); it runs on the "
          "Python forms, several times slower per round (benchmarks/README.md)")


class OptionalBuildExt(build_ext):
    """build_ext that turns a failed compile into a warning (setuptools' ``optional``
    flag does not cover every way a compiler can be missing)."""

    def run(self):
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - no compiler, a failed compile, ...
            _skip(f"{type(exc).__name__}: {exc}")

    def get_outputs(self):
        return [p for p in super().get_outputs() if Path(p).exists()]


def extensions():
    try:
        from Cython.Build import cythonize
    except ImportError:
        _skip("Cython is not installed in the build environment")
        return []
    sha = hashlib.sha256((HERE / SOURCE).read_bytes()).hexdigest()
    ext = Extension(
        "zflock.core._kernels",
        [str(SOURCE)],
        define_macros=[("ZFLOCK_KERNELS_SHA256", f'"{sha}"'), ("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
        extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
    )
    return cythonize([ext], language_level=3, quiet=True)


setup(ext_modules=extensions(), cmdclass={"build_ext": OptionalBuildExt})
