"""The compiled wire codec — the network shell's extension (zflock/net/_codec.pyx) — and
which form of the framing runs.

    encode_meas_all, parse_meas   the plant's N measurement messages of a round, a
                                  follower's parse of its own (wire ``MeasEncoder``,
                                  ``FollowerCodec``)
    encode_ctrl, parse_ctrl       a follower's answer, the plant's parse of each (wire
                                  ``FollowerCodec``, ``CtrlDecoder``); α sparse
    follower_round                a follower's whole round in one compiled call: parse,
                                  the core's law kernel (zflock/core/kernels.py
                                  ``FollowerKernel``, reached through _kernels.pxd), encode
                                  (agent/law.py ``CompiledLaw.step_wire``)
    pack_round_record             the plant's log record of a round (wire ``pack_round``)
    decode_records                the orchestrator's decoding of a telemetry batch (wire
                                  ``unpack_records``)

Each writes or accepts exactly the bytes of the wire package's general encoders and
decoders (the oracles, and the Python forms where the extension is not built; tests/test_wire.py,
tests/test_record_batch_decode.py hold them together).  The extension needs the core's
(it cimports its kernel): it runs only where ``zflock.core.kernels`` runs compiled, from
sources its build digest covers (``SOURCE_SHA256``: _codec.pyx and the core's
_kernels.pxd), and ``ZFLOCK_KERNELS=python`` selects the Python forms of both.
"""
from __future__ import annotations

from pathlib import Path

from zflock.core import kernels

_SOURCES = (Path(__file__).with_name("_codec.pyx"), Path(kernels.__file__).with_name("_kernels.pxd"))
"""What the extension's build digest covers (setup.py passes the same in)."""


def _load():
    if not kernels.AVAILABLE:  # (ZFLOCK_KERNELS=python, a big-endian host, a core not built or stale)
        return None, f"Python forms, as the core's kernels: {kernels.STATUS}"
    try:
        from zflock.net import _codec
    except ImportError as exc:
        return None, (f"Python forms: the compiled wire codec is not built ({exc}); "
                      "build it with `python -m pip install -e .` (needs a C compiler)")
    except Exception as exc:  # noqa: BLE001 - built against another layout of the core's kernel (its .pxd)
        return None, (f"Python forms: the compiled wire codec does not load beside the core's kernels "
                      f"({type(exc).__name__}: {exc}); rebuild both with `python -m pip install -e .`")
    if all(path.exists() for path in _SOURCES) and _codec.SOURCE_SHA256 != kernels.source_digest(_SOURCES):
        return None, ("Python forms: the compiled wire codec was built from another version of "
                      f"{' / '.join(path.name for path in _SOURCES)}; rebuild it with `python -m pip install -e .`")
    return _codec, f"compiled ({Path(_codec.__file__).name})"


_ext, STATUS = _load()
AVAILABLE = _ext is not None
"""Whether the compiled codec runs (``STATUS`` says which and why)."""

if AVAILABLE:
    follower_round = _ext.follower_round


def main() -> int:  # pragma: no cover - the kernels' two-line report
    return kernels.main()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
