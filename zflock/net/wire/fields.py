"""The checked fields every message family decodes (numbers, strings, array maps) and the
float blocks ``f`` its floats travel in (wire schema v3), and the compiled codec's handle
(zflock/net/codec.py)."""
from __future__ import annotations

import math
import sys
from typing import Any, Sequence

import numpy as np

from zflock.net import codec as _compiled
from zflock.net.wire.header import WireError

_F8 = np.dtype("<f8")
_I8 = np.dtype("<i8")
_B1 = np.dtype("|b1")
_RECORD_DTYPES = {"<f8": _F8, "<i8": _I8, "|b1": _B1}
_FLOAT_DTYPES = {"<f8": _F8}
_LITTLE = sys.byteorder == "little"


# ----------------------------------------------------------------------------- arrays


_SCAN_BYTES = 512
"""Up to this size a float block is checked for finiteness value by value in Python,
above it with numpy (the two cost the same at ~64 floats, measured)."""


def _first_nonfinite(f: bytes) -> int | None:
    """Index of the first non-finite number in ``f`` (little-endian float64s), or None."""
    if _LITTLE and len(f) <= _SCAN_BYTES:
        if all(map(math.isfinite, memoryview(f).cast("d"))):
            return None
    elif bool(np.isfinite(np.frombuffer(f, dtype=_F8)).all()):
        return None
    return int(np.flatnonzero(~np.isfinite(np.frombuffer(f, dtype=_F8)))[0])


def _shape_str(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def unpack_array(obj: Any, name: str, shape: tuple[int, ...], dtypes: dict) -> np.ndarray:
    """Validate and decode an array map of ``shape`` and one of ``dtypes`` (float64 ones
    finite): a read-only view of the message's bytes."""
    # fast path: a float64 array of the expected shape (every record of a healthy run)
    if type(obj) is dict and obj.get("dtype") == "<f8":
        data = obj.get("data")
        if (type(data) is bytes and obj.get("shape") == list(shape)
                and len(data) == 8 * math.prod(shape)):
            if _first_nonfinite(data) is not None:
                raise WireError(f"field '{name}' holds a non-finite number")
            arr = np.frombuffer(data, dtype=_F8)
            return arr.reshape(shape) if len(shape) != 1 else arr
    return _unpack_array_checked(obj, name, shape, dtypes)


def _unpack_array_checked(obj: Any, name: str, shape: tuple[int, ...], dtypes: dict) -> np.ndarray:
    if type(obj) is not dict:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected an array map")
    dtype_name = obj.get("dtype")
    dt = dtypes.get(dtype_name) if type(dtype_name) is str else None
    if dt is None:
        raise WireError(f"field '{name}' has dtype {dtype_name!r}, expected '<f8'")
    shp = obj.get("shape")
    if type(shp) is not list or not all(type(s) is int and 0 <= s < 1 << 31 for s in shp):
        raise WireError(f"field '{name}' has a malformed shape {shp!r}")
    if tuple(shp) != shape:
        raise WireError(f"field '{name}' has shape {_shape_str(shp)}, expected {_shape_str(shape)}")
    data = obj.get("data")
    if type(data) is not bytes:
        raise WireError(f"field '{name}' has no binary data")
    if len(data) != math.prod(shp) * dt.itemsize:
        raise WireError(f"field '{name}' has {len(data)} bytes for shape {_shape_str(shp)}")
    arr = np.frombuffer(data, dtype=dt)
    if dt is _F8 and not np.isfinite(arr).all():
        raise WireError(f"field '{name}' holds a non-finite number")
    return arr.reshape(shp) if len(shp) != 1 else arr


def _float(obj: Any, name: str) -> float:
    if type(obj) is not float and type(obj) is not int:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected a number")
    x = float(obj)
    if not math.isfinite(x):
        raise WireError(f"field '{name}' = {x!r} is not finite")
    return x


def _int(obj: Any, name: str, lo: int = 0, hi: int = 1 << 62) -> int:
    if type(obj) is not int:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected an integer")
    if not lo <= obj <= hi:
        raise WireError(f"field '{name}' = {obj} is outside {lo}..{hi}")
    return obj


def _str(obj: Any, name: str, limit: int = 256) -> str:
    if type(obj) is not str:
        raise WireError(f"field '{name}' is {type(obj).__name__}, expected a string")
    if len(obj) > limit:
        raise WireError(f"field '{name}' is longer than {limit} characters")
    return obj


# ----------------------------------------------------------------------------- float blocks


def _block(arrays) -> bytes:
    """Arrays as one block of little-endian float64, each in C order, one after another."""
    return b"".join(x.tobytes() if type(x) is np.ndarray and x.dtype == _F8
                    else np.ascontiguousarray(x, dtype=_F8).tobytes() for x in arrays)


def _checked_block(msg: dict, dims_expected: list, total: int) -> bytes:
    """The message's float block ``f`` once ``dims`` and its length are as expected."""
    got = msg.get("dims")
    if got != dims_expected:
        raise WireError(f"field 'dims' = {got!r}, expected {dims_expected}")
    f = msg.get("f")
    if type(f) is not bytes:
        raise WireError("field 'f' (the float block) is missing or not binary")
    if len(f) != 8 * total:
        raise WireError(f"field 'f' has {len(f)} bytes, expected {8 * total} for dims {dims_expected}")
    return f


def _nonfinite(names: Sequence[str], sizes: Sequence[int], bad: int, value: float) -> WireError:
    """The error for element ``bad`` of a block (``value`` is not finite), naming its part."""
    lo = 0
    for name, n in zip(names, sizes):  # noqa: B007 (the part found is named after the loop)
        if bad < lo + n:
            break
        lo += n
    return WireError(f"'{name}' holds a non-finite number ({value!r} at element {bad - lo})")


def _unblock(msg: dict, dims_expected: list, parts: list[tuple[str, tuple]]) -> list[np.ndarray]:
    """Validate the message's ``dims`` and float block ``f`` and cut it into arrays:
    ``parts`` lists (name, shape) in block order.  The arrays are read-only views of the
    message's bytes (no copy), as the plant's own measurements are read-only."""
    sizes = [math.prod(sh) for _, sh in parts]
    total = sum(sizes)
    f = _checked_block(msg, dims_expected, total)
    a = np.frombuffer(f, dtype=_F8)
    bad = _first_nonfinite(f)
    if bad is not None:
        raise _nonfinite([name for name, _ in parts], sizes, bad, float(a[bad]))
    out = []
    lo = 0
    for (_, sh), n in zip(parts, sizes):
        part = a[lo:lo + n]
        out.append(part.reshape(sh) if len(sh) != 1 else part)
        lo += n
    return out


# ----------------------------------------------------------------------------- the compiled codec


def _codec():
    """The compiled wire codec (zflock/net/_codec.pyx), or None where its Python forms run."""
    return _compiled._ext
