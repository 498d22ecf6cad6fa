"""Builds zflock's compiled kernels (zflock/core/_kernels.pyx) with the package; the rest of
the metadata is in pyproject.toml.

    python -m pip install -e .        # or: python setup.py build_ext --inplace

The extension is optional: without a C compiler (or Cython) the build warns and zflock
runs on its pure-Python/numpy forms of the same functions (zflock/core/kernels.py says
which, and ``python -m zflock.core.kernels`` reports what this install uses).  Floating
point is kept exact: no fast-math, no FMA contraction, so the compiled follower step
equals the Python one bit for bit.
"""
import hashlib
from pathlib import Path

from setuptools import Extension, setup

SOURCE = Path(__file__).parent / "zflock" / "core" / "_kernels.pyx"


def extensions():
    try:
        from Cython.Build import cythonize
    except ImportError:  # no Cython in the build environment: build without the kernels
        print("warning: Cython not found; zflock is built without its compiled kernels")
        return []
    sha = hashlib.sha256(SOURCE.read_bytes()).hexdigest()
    ext = Extension(
        "zflock.core._kernels",
        [str(SOURCE.relative_to(Path(__file__).parent))],
        define_macros=[("ZFLOCK_KERNELS_SHA256", f'"{sha}"'), ("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
        extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
        optional=True,  # a failed compile is a warning: the Python forms run instead
    )
    return cythonize([ext], language_level=3, quiet=True)


setup(ext_modules=extensions())
