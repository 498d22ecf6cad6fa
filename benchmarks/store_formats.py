"""Which on-disk format for a run's arrays: the measurement behind zflock/store/.

    python benchmarks/store_formats.py [--followers 16 64] [--rounds 2000] [--kills 12]

Real records (``zflock bench``'s scenario for N followers, in-process) are turned into one
array per quantity (t, q, qd, q0, qd0, qdd0, u, v, v_dot, s, theta_hat, alpha, beta, and
the adjacency as bool) and written block by block, ``--block`` rounds at a time (as a
run's writer flushes), by each candidate:

* ``zflock``: the run's own writer (zflock/store/), fed records as a run feeds
  it: Zarr format 2 written by hand, Blosc-LZ4 + shuffle, Fortran order within a chunk,
  chunks of about 4 MiB, flushed when full and every second (its own chunking: ``--chunk``
  and ``--block`` do not apply);
* ``npy``: one ``.npy`` per quantity, rows appended, the header's shape rewritten in place
  after each block (numpy alone reads it, memory-mapped);
* ``zarr-zstd``: Zarr format 2 (zarr-python 3), Blosc(zstd, level 3, byte shuffle), chunks of
  ``--chunk`` rounds, consolidated metadata after each block;
* ``zarr-lz4``: the same with Blosc(lz4);
* ``hdf5-gzip``: one HDF5 file (h5py), chunked datasets, gzip level 1 + shuffle, resized and
  flushed after each block;
* ``hdf5-swmr``: the same in SWMR mode (libver latest), the mode meant to survive a writer.

For each: CPU time per round written (the writer's own, records already in memory), bytes
on disk per round, the time to read every array back whole, and ``--kills`` runs of a
writer process killed with SIGKILL at a random moment, counting those whose file(s) then
open with the format's own reader (no repair tool) and hold rows equal to what was written.
A format missing from this environment (h5py, zarr) is skipped with a note.
"""
from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

QUANTITIES = ("t", "q", "qd", "q0", "qd0", "qdd0", "u", "v", "v_dot", "s", "theta_hat", "alpha", "beta", "adjacency")


def make_arrays(n: int, rounds: int) -> dict[str, np.ndarray]:
    from orchestrator.bench import scaled_scenario
    from orchestrator.run.inproc import iter_rounds

    sc = scaled_scenario(n, rounds)
    recs = [r for r in iter_rounds(sc) if not r["final"]]
    out = {"t": np.array([r["t"] for r in recs])}
    for key in QUANTITIES[1:-1]:
        out[key] = np.stack([np.asarray(r[key]) for r in recs])
    adj = np.zeros((len(recs), n, n + 1), dtype=bool)
    for k, r in enumerate(recs):
        for i0, ids in enumerate(r["neighbours"]):
            adj[k, i0, list(ids)] = True
    out["adjacency"] = adj
    return out


# --------------------------------------------------------------------------- writers


class NpyWriter:
    HEADER = 128

    def __init__(self, path: Path, like: dict, chunk: int):
        path.mkdir(parents=True, exist_ok=True)
        self.files = {}
        self.rows = 0
        for key, a in like.items():
            f = open(path / f"{key}.npy", "wb+")
            self.files[key] = (f, a.dtype, a.shape[1:])
            self._header(key)

    def _header(self, key):
        f, dtype, tail = self.files[key]
        hdr = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
               "shape": (self.rows,) + tuple(tail)}
        text = repr(hdr).encode("latin1")
        text = text + b" " * (self.HEADER - 10 - 1 - len(text)) + b"\n"
        f.seek(0)
        f.write(b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text)

    def append(self, block: dict) -> None:
        rows = len(block["t"])
        for key, a in block.items():
            f = self.files[key][0]
            f.seek(0, 2)
            f.write(np.ascontiguousarray(a).tobytes())
        self.rows += rows
        for key in block:
            self.files[key][0].flush()
            self._header(key)
            self.files[key][0].flush()

    def close(self):
        for f, *_ in self.files.values():
            f.close()


def npy_read(path: Path) -> dict:
    return {key: np.load(path / f"{key}.npy", mmap_mode="r")[:] for key in QUANTITIES}


class ZarrWriter:
    def __init__(self, path: Path, like: dict, chunk: int, cname: str = "zstd"):
        import zarr
        from numcodecs import Blosc

        self.zarr = zarr
        self.root = zarr.open_group(str(path), mode="w", zarr_format=2)
        comp = Blosc(cname=cname, clevel=3, shuffle=Blosc.SHUFFLE)
        self.arrays = {}
        for key, a in like.items():
            self.arrays[key] = self.root.create_array(
                key, shape=(0,) + a.shape[1:], chunks=(chunk,) + a.shape[1:], dtype=a.dtype,
                compressors=comp, fill_value=0)
        self.rows = 0
        self.path = path

    def append(self, block: dict) -> None:
        rows = len(block["t"])
        for key, a in block.items():
            arr = self.arrays[key]
            arr.resize((self.rows + rows,) + a.shape[1:])
            arr[self.rows:self.rows + rows] = a
        self.rows += rows
        self.zarr.consolidate_metadata(str(self.path), zarr_format=2)

    def close(self):
        pass


def zarr_read(path: Path) -> dict:
    import zarr

    g = zarr.open_consolidated(str(path), mode="r", zarr_format=2)
    return {key: g[key][:] for key in QUANTITIES}


class H5Writer:
    def __init__(self, path: Path, like: dict, chunk: int, swmr: bool = False):
        import h5py

        self.f = h5py.File(path, "w", libver="latest" if swmr else "earliest")
        self.ds = {}
        for key, a in like.items():
            self.ds[key] = self.f.create_dataset(
                key, shape=(0,) + a.shape[1:], maxshape=(None,) + a.shape[1:], chunks=(chunk,) + a.shape[1:],
                dtype=a.dtype, compression="gzip", compression_opts=1, shuffle=True)
        if swmr:
            self.f.swmr_mode = True
        self.rows = 0

    def append(self, block: dict) -> None:
        rows = len(block["t"])
        for key, a in block.items():
            ds = self.ds[key]
            ds.resize(self.rows + rows, axis=0)
            ds[self.rows:] = a
        self.rows += rows
        self.f.flush()

    def close(self):
        self.f.close()


def h5_read(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return {key: f[key][:] for key in QUANTITIES}


class ZflockWriter:
    """The run's own writer (zflock/store/): Zarr format 2, Blosc-LZ4 + shuffle over
    Fortran-ordered chunks, written by hand (chunk files and metadata renamed into place),
    flushed when a chunk fills and every second; fed records, as a run feeds it."""

    def __init__(self, path: Path, like: dict, chunk: int):
        from zflock.store import RunLogWriter

        n = like["q"].shape[1]
        self.w = RunLogWriter(path, {"n_followers": n})
        self.n = n

    def append_records(self, records) -> None:
        for r in records:
            self.w.write(r)

    def close(self):
        self.w.close()


def records_of(arrays: dict, start: int = 0, stop: int | None = None) -> list[dict]:
    from zflock.store import adjacency_to_neighbours

    stop = len(arrays["t"]) if stop is None else stop
    out = []
    for r in range(start, stop):
        rec = {"k": r, "t": float(arrays["t"][r]), "final": False,
               "neighbours": adjacency_to_neighbours(arrays["adjacency"][r])}
        for key in QUANTITIES[1:-1]:
            rec[key] = arrays[key][r]
        out.append(rec)
    return out


def zflock_read(path: Path) -> dict:
    from zflock.store import open_run

    run = open_run(path)
    return {key: run.array(key) for key in QUANTITIES}


FORMATS = {
    "zflock": (lambda p, like, c: ZflockWriter(p, like, c), zflock_read, "dir"),
    "npy": (lambda p, like, c: NpyWriter(p, like, c), npy_read, "dir"),
    "zarr-zstd": (lambda p, like, c: ZarrWriter(p, like, c, "zstd"), zarr_read, "dir"),
    "zarr-lz4": (lambda p, like, c: ZarrWriter(p, like, c, "lz4"), zarr_read, "dir"),
    "hdf5-gzip": (lambda p, like, c: H5Writer(p, like, c), h5_read, "file"),
    "hdf5-swmr": (lambda p, like, c: H5Writer(p, like, c, swmr=True), h5_read, "file"),
}


def available(fmt: str) -> str | None:
    mod = "zarr" if fmt.startswith("zarr") else "h5py" if fmt.startswith("hdf5") else None
    if mod is None:
        return None
    try:
        __import__(mod)
    except ImportError:
        return f"{mod} not installed"
    return None


def disk_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def blocks_of(arrays: dict, block: int):
    K = len(arrays["t"])
    for s in range(0, K, block):
        yield {k: a[s:s + block] for k, a in arrays.items()}


def measure(fmt: str, arrays: dict, block: int, chunk: int, tmp: Path) -> dict:
    make, read, _ = FORMATS[fmt]
    path = tmp / fmt
    like = {k: a[:1] for k, a in arrays.items()}
    recs = records_of(arrays) if fmt == "zflock" else None
    t0 = time.process_time()
    w = make(path, like, chunk)
    if recs is not None:
        w.append_records(recs)
    else:
        for b in blocks_of(arrays, block):
            w.append(b)
    w.close()
    cpu = time.process_time() - t0
    K = len(arrays["t"])
    t1 = time.perf_counter()
    back = read(path)
    read_s = time.perf_counter() - t1
    equal = all(np.array_equal(back[k], arrays[k]) for k in QUANTITIES)
    return {"format": fmt, "write_us_per_round": 1e6 * cpu / K, "bytes_per_round": disk_bytes(path) / K,
            "read_s": read_s, "equal": equal}


# --------------------------------------------------------------------------- kill -9


def _kill_child(fmt: str, npz: str, path: str, block: int, chunk: int) -> None:
    """Write the arrays over and over, block after block, until killed."""
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    make = FORMATS[fmt][0]
    w = make(Path(path), {k: a[:1] for k, a in arrays.items()}, chunk)
    recs = records_of(arrays) if fmt == "zflock" else None
    print("started", flush=True)
    while True:
        if recs is not None:
            w.append_records(recs)
            continue
        for b in blocks_of(arrays, block):
            w.append(b)


def kill_test(fmt: str, npz: Path, arrays: dict, block: int, chunk: int, tmp: Path, kills: int, seed: int) -> dict:
    rng = random.Random(seed)
    read = FORMATS[fmt][1]
    ok = 0
    rows = []
    failures: list[str] = []
    K = len(arrays["t"])
    for i in range(kills):
        path = tmp / f"kill-{fmt}-{i}"
        p = subprocess.Popen([sys.executable, __file__, "--kill-child", fmt, str(npz), str(path), str(block),
                              str(chunk)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        p.stdout.readline()  # "started"
        time.sleep(rng.uniform(0.05, 1.5))
        p.send_signal(signal.SIGKILL)
        p.wait()
        try:
            back = read(path)
            n_rows = min(len(back[k]) for k in QUANTITIES)
            lengths = {len(back[k]) for k in QUANTITIES}
            idx = np.arange(n_rows) % K
            good = all(np.array_equal(back[k][:n_rows], arrays[k][idx]) for k in QUANTITIES)
            if good:
                ok += 1
                rows.append(n_rows)
            else:
                failures.append("rows differ")
            if len(lengths) > 1:
                failures.append(f"arrays of different lengths {sorted(lengths)}")
        except Exception as exc:  # noqa: BLE001 - any failure to read counts
            failures.append(f"{type(exc).__name__}: {str(exc)[:90]}")
        shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
    return {"kills": kills, "readable_and_equal": ok, "failures": failures[:4]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--block", type=int, default=100, help="rounds per flush")
    ap.add_argument("--chunk", type=int, default=500, help="rounds per chunk (zarr, hdf5)")
    ap.add_argument("--kills", type=int, default=12)
    ap.add_argument("--formats", nargs="+", default=list(FORMATS))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--kill-child", nargs=5, help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.kill_child:
        fmt, npz, path, block, chunk = ns.kill_child
        _kill_child(fmt, npz, path, int(block), int(chunk))
        return 0
    rows = []
    with tempfile.TemporaryDirectory(prefix="zflock-formats-") as td:
        tmp = Path(td)
        for n in ns.followers:
            print(f"records for {n} followers, {ns.rounds} rounds ...", file=sys.stderr, flush=True)
            arrays = make_arrays(n, ns.rounds)
            npz = tmp / f"src-{n}.npz"
            np.savez(npz, **arrays)
            raw = sum(a.nbytes for a in arrays.values()) / ns.rounds
            for fmt in ns.formats:
                why = available(fmt)
                if why:
                    print(f"  {fmt}: skipped ({why})", file=sys.stderr)
                    continue
                print(f"  {fmt} ...", file=sys.stderr, flush=True)
                row = {"followers": n, "raw_bytes_per_round": raw, **measure(fmt, arrays, ns.block, ns.chunk, tmp)}
                if ns.kills:
                    row.update(kill_test(fmt, npz, arrays, ns.block, ns.chunk, tmp, ns.kills, seed=n))
                rows.append(row)
                print("   ", json.dumps(row), file=sys.stderr, flush=True)
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"run store formats: {ns.rounds} rounds, flushed every {ns.block}, chunks of {ns.chunk}")
    for col in ("N", "format", "write [µs/round]", "disk [B/round]", "raw [B/round]", "read all [s]",
                "kill -9: readable & equal", "failures"):
        t.add_column(col, justify="right" if col not in ("format", "failures") else "left")
    for r in rows:
        t.add_row(str(r["followers"]), r["format"], f"{r['write_us_per_round']:.1f}", f"{r['bytes_per_round']:.0f}",
                  f"{r['raw_bytes_per_round']:.0f}", f"{r['read_s']:.3f}",
                  f"{r.get('readable_and_equal', '-')}/{r.get('kills', '-')}", "; ".join(r.get("failures", []))[:80])
    Console(width=200).print(t)
    if ns.json:
        ns.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
