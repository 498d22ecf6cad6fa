"""Builds zflock's two compiled extensions with the package; the rest of the metadata is in
pyproject.toml:

    zflock.core._kernels   zflock/core/_kernels.pyx (+ _kernels.pxd): the physics — models,
                           potentials, the follower's law, the plant's RK4, the neighbour search
    zflock.net._codec      zflock/net/_codec.pyx: the msgpack framing of the per-round
                           messages and records, and the follower's fused round, which cimports
                           the core's kernel through zflock/core/_kernels.pxd

    python -m pip install -e .        # or, in a source tree: python setup.py build_ext --inplace

Both are optional: without a C compiler (or Cython) the build prints a warning and zflock
runs on its Python/numpy forms of the same functions (zflock/core/kernels.py and
zflock/net/codec.py say which; ``python -m zflock.core.kernels`` reports what this install
uses).  With ``ZFLOCK_REQUIRE_KERNELS=1`` a build that cannot compile either fails instead
(CI).  Floating point is kept exact: no fast-math, no FMA contraction, so the compiled
follower step equals the Python one bit for bit.
"""
import hashlib
import os
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
REQUIRED = os.environ.get("ZFLOCK_REQUIRE_KERNELS") == "1"
FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]
EXTENSIONS = [  # (module, its .pyx, the digest's macro, the sources the digest covers: the Python faces check them)
    ("zflock.core._kernels", "zflock/core/_kernels.pyx", "ZFLOCK_KERNELS_SHA256",
     ["zflock/core/_kernels.pyx", "zflock/core/_kernels.pxd"]),
    ("zflock.net._codec", "zflock/net/_codec.pyx", "ZFLOCK_CODEC_SHA256",
     ["zflock/net/_codec.pyx", "zflock/core/_kernels.pxd"]),
]


def _skip(why: str, what: str = "compiled kernels") -> None:
    if REQUIRED:
        raise SystemExit(f"error: zflock's {what} cannot be built: {why}")
    print(f"warning: zflock is installed without its {what} ({why}); it runs on the "
          "Python forms, several times slower per round (benchmarks/README.md)")


def source_digest(paths) -> str:
    """SHA-256 of the files' bytes one after another (zflock/core/kernels.py ``source_digest``)."""
    h = hashlib.sha256()
    for rel in paths:
        h.update((HERE / rel).read_bytes())
    return h.hexdigest()


class OptionalBuildExt(build_ext):
    """build_ext that turns a failed compile into a warning, extension by extension
    (setuptools' ``optional`` flag does not cover every way a compiler can be missing)."""

    def run(self):
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - no compiler, a failed compile, ...
            _skip(f"{type(exc).__name__}: {exc}")

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001 - one extension failed: the other may still build
            self.failed = getattr(self, "failed", set()) | {ext.name}
            _skip(f"{ext.name}: {type(exc).__name__}: {exc}",
                  "compiled wire codec" if ext.name == "zflock.net._codec" else "compiled kernels")

    def copy_extensions_to_source(self):  # --inplace / editable: only what was built
        kept, failed = self.extensions, getattr(self, "failed", set())
        self.extensions = [ext for ext in kept if ext.name not in failed]
        try:
            super().copy_extensions_to_source()
        finally:
            self.extensions = kept

    def get_outputs(self):
        return [p for p in super().get_outputs() if Path(p).exists()]


def extensions():
    try:
        from Cython.Build import cythonize
    except ImportError:
        _skip("Cython is not installed in the build environment")
        return []
    exts = [Extension(name, [source],
                      define_macros=[(macro, f'"{source_digest(covered)}"'),
                                     ("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
                      extra_compile_args=FLAGS)
            for name, source, macro, covered in EXTENSIONS]
    # include_path: the codec's ``cimport zflock.core._kernels`` finds zflock/core/_kernels.pxd here
    return cythonize(exts, language_level=3, quiet=True, include_path=[str(HERE)])


setup(ext_modules=extensions(), cmdclass={"build_ext": OptionalBuildExt})
