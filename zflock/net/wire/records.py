"""The per-round log records inside telemetry (wire schema v3): packed as msgpack with
array maps and α sparse, the plant's compiled packer (``pack_round``), and the validated
decoders of one record and of a telemetry batch (``unpack_records``, compiled first)."""
from __future__ import annotations

import math
from itertools import chain
from typing import Any, Sequence

import msgpack
import numpy as np

from zflock.core.faults import fault_key_shapes
from zflock.core.record import CONTROL_KEYS, OPTIONAL_KEYS, STATE_KEYS, alpha_dense, alpha_sparse
from zflock.core.types import Measurements
from zflock.net.wire.fields import (_B1, _F8, _FLOAT_DTYPES, _I8, _RECORD_DTYPES, _codec, _first_nonfinite, _float,
                                    _int, _unpack_array_checked, unpack_array)
from zflock.net.wire.header import Dims, WireError


def _record_default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.str not in _RECORD_DTYPES:
            arr = arr.astype(_F8)
        return {"nd": 1, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    raise TypeError(f"cannot send a value of type {type(obj).__name__} in a record")


def pack_record(record: dict) -> bytes:
    """One log record (zflock/core/record.py) as msgpack, arrays as array maps, α sparse
    (``_pack_alpha``); ``unpack_record`` gives the same record back, α dense."""
    alpha = record.get("alpha")
    if type(alpha) is np.ndarray and alpha.ndim == 2 and alpha.shape[1] == alpha.shape[0] + 1 and alpha.dtype == _F8:
        record = dict(record, alpha=_pack_alpha(alpha))  # (another α is packed as it is: the reader rejects it)
    return msgpack.packb(record, default=_record_default, use_bin_type=True)


def pack_round(plant, leader, measurements, controls, faults=None, answered=None) -> bytes:
    """``pack_record(make_record(plant, leader, measurements, controls, faults))`` — the
    same bytes — in one compiled call from the plant's arrays when the round has no fault
    fields and the compiled codec is built (the plant packs a record every round); else exactly
    that.  ``answered`` ((n,) bool, runs under ``runtime.on_follower_loss`` "drift" or
    "restart") is the record's optional last key ``ANSWERED_KEY`` (zflock/core/outages.py),
    packed by the same call."""
    ext = _codec()
    if (ext is not None and faults is None and isinstance(measurements, Measurements)
            and type(controls).__name__ == "Controls" and controls.flat.dtype == _F8
            and (answered is None or (type(answered) is np.ndarray and answered.dtype == _B1
                                      and answered.shape == (controls.flat.shape[0],)))):
        fill, offsets, cols, vals = alpha_sparse(controls.alpha)
        return ext.pack_round_record(int(plant.round), float(plant.t), plant.q, plant.qd, leader.q, leader.qd,
                                     leader.qdd, measurements.offsets, measurements.cols, controls.flat,
                                     controls.p, controls.n_params,
                                     (fill.tobytes(), offsets.tobytes(), cols.tobytes(), vals.tobytes()),
                                     None if answered is None else np.ascontiguousarray(answered).tobytes())
    from zflock.core.outages import ANSWERED_KEY
    from zflock.core.record import make_record

    record = make_record(plant, leader, measurements, controls, faults)
    if answered is not None:
        record[ANSWERED_KEY] = answered
    return pack_record(record)


def _pack_alpha(alpha) -> dict:
    """A record's α (n, n+1) as the sparse array map

        {"nd": 1, "dtype": "<f8", "shape": [n, n+1], "sparse": "rows-fill",
         "fill": <n f8>, "offsets": <n+1 i8>, "cols": <E i8>, "vals": <E f8>}

    (zflock/core/record.py ``alpha_sparse``: row i−1's own entry α_ii stands for every
    entry with its bits, the others are listed): O(edges) bytes a round, not O(n²)."""
    a = np.asarray(alpha)
    fill, offsets, cols, vals = alpha_sparse(a)
    return {"nd": 1, "dtype": "<f8", "shape": list(a.shape), "sparse": "rows-fill",
            "fill": fill.astype(_F8, copy=False).tobytes(), "offsets": offsets.astype(_I8, copy=False).tobytes(),
            "cols": cols.astype(_I8, copy=False).tobytes(), "vals": vals.astype(_F8, copy=False).tobytes()}


def unpack_alpha(obj: Any, n: int) -> np.ndarray:
    """The dense (n, n+1) α of a record's sparse array map (``_pack_alpha``), every part
    checked at once (lengths, offsets from 0 non-decreasing to E, each row's columns
    ascending in 0..n without the row's own, finite values)."""
    if type(obj) is not dict or obj.get("sparse") != "rows-fill":
        raise WireError("record field 'alpha' is not a sparse array map")
    if obj.get("shape") != [n, n + 1] or obj.get("dtype") != "<f8":
        raise WireError(f"record field 'alpha' has shape {obj.get('shape')!r}, expected [{n}, {n + 1}]")
    parts: dict[str, np.ndarray] = {}
    for name, dt in (("fill", _F8), ("offsets", _I8), ("cols", _I8), ("vals", _F8)):
        data = obj.get(name)
        if type(data) is not bytes or len(data) % 8:
            raise WireError(f"record field 'alpha' has no valid '{name}'")
        parts[name] = np.frombuffer(data, dtype=dt)
    fill, offsets, cols, vals = parts["fill"], parts["offsets"], parts["cols"], parts["vals"]
    from zflock.core import kernels

    if kernels.AVAILABLE:  # the same checks and the same α, in one compiled pass
        try:
            return kernels.alpha_dense_checked(fill, offsets, cols, vals, n)
        except ValueError as exc:
            text = str(exc)
            raise WireError("field 'alpha' holds a non-finite number" if text == "non-finite"
                            else f"record field 'alpha': {text}") from None
    E = len(cols)
    if len(fill) != n or len(offsets) != n + 1 or len(vals) != E:
        raise WireError("record field 'alpha': parts of inconsistent lengths")
    steps = np.diff(offsets)
    if offsets[0] != 0 or offsets[-1] != E or (steps < 0).any():
        raise WireError("record field 'alpha': offsets not rising from 0 to the entries")
    if E:
        rows = np.repeat(np.arange(n), steps)
        first = np.zeros(E, dtype=bool)
        first[offsets[:-1][steps > 0]] = True
        if ((cols < 0).any() or (cols > n).any() or (cols == rows + 1).any()
                or (~first[1:] & (cols[1:] <= cols[:-1])).any()):
            raise WireError("record field 'alpha': a row's columns are not ascending agent ids without its own")
    if not (np.isfinite(fill).all() and np.isfinite(vals).all()):
        raise WireError("field 'alpha' holds a non-finite number")
    return alpha_dense(fill, offsets, cols, vals)


_RECORD_SHAPES = {  # key -> shape given Dims
    "q": lambda d: (d.n, d.p), "qd": lambda d: (d.n, d.p),
    "q0": lambda d: (d.p,), "qd0": lambda d: (d.p,), "qdd0": lambda d: (d.p,),
    "u": lambda d: (d.n, d.p), "v": lambda d: (d.n, d.p), "v_dot": lambda d: (d.n, d.p),
    "s": lambda d: (d.n, d.p), "theta_hat": lambda d: (d.n, d.n_params),
    "alpha": lambda d: (d.n, d.n + 1), "beta": lambda d: (d.n,),
}


_RECORD_PLANS: dict = {}


def _record_plan(dims: Dims) -> tuple:
    """``(key, shape list, shape, bytes)`` of every float64 array a record of ``dims``
    carries, in the record's key order (α separately: sparse on the wire)."""
    plan = _RECORD_PLANS.get(dims)
    if plan is None:
        plan = []
        for key in STATE_KEYS + CONTROL_KEYS:
            shape = _RECORD_SHAPES[key](dims)
            plan.append((key, list(shape), shape, 8 * math.prod(shape)))
        plan = _RECORD_PLANS[dims] = tuple(plan)
    return plan


def _check_finite(keys: list, blocks: list) -> None:
    """One finiteness check over the float64 blocks of fields ``keys`` (in order); the
    first field holding a non-finite number is named."""
    if keys and _first_nonfinite(b"".join(blocks)) is not None:
        for key, data in zip(keys, blocks):
            if _first_nonfinite(data) is not None:
                raise WireError(f"field '{key}' holds a non-finite number")


def unpack_record(data: bytes, dims: Dims) -> dict:
    """Decode and validate one packed log record (keys, types, shapes, finite floats).
    Its arrays are read-only views of ``data`` (records are only read: logged, monitored).
    The arrays of the usual form (float64 of the expected shape) are checked for
    finiteness in one pass over all of them; the first problem in key order is the one
    reported, as when each was checked in turn."""
    try:
        raw = msgpack.unpackb(data, raw=False)
    except Exception as exc:  # noqa: BLE001
        raise WireError(f"record is not msgpack ({type(exc).__name__})") from None
    if type(raw) is not dict:
        raise WireError("record is not a map")
    rec: dict = {}
    rec["k"] = _int(raw.get("k"), "k")
    rec["t"] = _float(raw.get("t"), "t")
    final = raw.get("final")
    if type(final) is not bool:
        raise WireError("record field 'final' is not a bool")
    rec["final"] = final
    keys: list = []  # fields taken on the fast path, not yet checked for finiteness
    blocks: list = []
    frombuffer = np.frombuffer
    for key, shape_list, shape, nbytes in _record_plan(dims):
        if final and key in CONTROL_KEYS:
            break
        value = raw.get(key)
        if type(value) is dict:
            blob = value.get("data")
            if (type(blob) is bytes and len(blob) == nbytes and value.get("dtype") == "<f8"
                    and value.get("shape") == shape_list and "sparse" not in value):
                keys.append(key)
                blocks.append(blob)
                arr = frombuffer(blob, dtype=_F8)
                rec[key] = arr.reshape(shape) if len(shape) != 1 else arr
                continue
        try:  # another form (α sparse, the usual case for α) or a malformed field
            if key == "alpha" and type(value) is dict and "sparse" in value:
                rec[key] = alpha = unpack_alpha(value, dims.n)
                alpha.setflags(write=False)  # read-only as the record's other arrays (and the batch decoder's α)
            else:  # (float64 only: these are the record's float quantities)
                rec[key] = unpack_array(value, key, shape, _FLOAT_DTYPES)
        except WireError:
            _check_finite(keys, blocks)  # an earlier field's problem comes first
            raise
    _check_finite(keys, blocks)
    nb = raw.get("neighbours")
    ok = False
    if type(nb) is list and len(nb) == dims.n and all(type(row) is list for row in nb):
        flat = list(chain.from_iterable(nb))
        ok = not flat or (set(map(type, flat)) == {int} and min(flat) >= 0 and max(flat) <= dims.n)
    if not ok:
        raise WireError("record field 'neighbours' is not n lists of agent ids")
    rec["neighbours"] = nb
    if not final and any(key in raw for key in OPTIONAL_KEYS):  # the optional fault keys, validated
        for key, (shape, dtype) in fault_key_shapes(dims.n, dims.p).items():
            if key in raw:
                rec[key] = _unpack_array_checked(raw[key], key, shape, {dtype: _RECORD_DTYPES[dtype]})
    for key, value in raw.items():  # keep extra fields a newer plant adds
        if key not in rec:
            rec[key] = value
    return rec


def unpack_records(packed: Sequence[bytes], dims: Dims, columns: dict | None = None) -> list:
    """``unpack_record`` of each record of a telemetry batch: the decoded dict, or the
    ``WireError`` it raises (the instance, in the batch's place).  With the compiled codec built,
    the records in the layout the plant's packer writes are decoded in one compiled pass
    (zflock/net/_codec.pyx ``decode_records``: the same checks, the same dicts, their
    arrays read-only rows of one block per quantity of the batch); any other record — one
    to reject among them — goes through ``unpack_record``, which names the reason.

    ``columns``, if given, gets those blocks when every record of the batch was decoded
    so and none is final: key → array whose row j is record j's value, for each key all
    the records carry (zflock/store/ ``write_many`` stores them in one copy)."""
    ext = _codec()
    decode = getattr(ext, "decode_records", None) if ext is not None else None
    packed = list(packed)
    blocks: dict | None = {} if columns is not None else None
    out: list = decode(packed, dims.n, dims.p, dims.n_params, blocks) if decode is not None else [None] * len(packed)
    compiled = True
    for j, rec in enumerate(out):
        if rec is None:
            compiled = False
            try:
                out[j] = unpack_record(packed[j], dims)
            except WireError as exc:
                out[j] = exc
    if columns is not None and blocks and compiled and not any(rec["final"] for rec in out):
        m = len(out)
        columns.update((key, block) for key, block in blocks.items() if len(block) == m)
    return out
