"""Compare two runs' stores: the largest absolute difference per logged quantity.

    zflock compare RUN_A RUN_B [--tol 0]

Both runs' stores (zflock/store/) are read block by block (memory does not grow
with the runs' length) and matched by round k.  For every quantity (t, q, qd, q0, qd0,
qdd0, u, v, v_dot, s, theta_hat, alpha, beta, and any extra one both hold) the largest
|a − b| over the common rounds is reported; ``neighbours`` (the stored adjacency) count
the rounds where any follower's neighbour set differs; the final records are compared
the same way.  The runs differ when any difference exceeds ``tol``, when a quantity is
missing from one or has another shape, or when the rounds held are not the same: runs of
different length are compared over the rounds both hold, and the report says how many
rounds each holds and which are only in one (a non-finite value counts as infinite
difference unless both runs hold the same one).  A store the writer did not close (a
killed run) is compared over what it holds, and the report says so.  With ``tol = 0``
"equal" means bit for bit: every float64 identical.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zflock.store import RunReader, open_run
from zflock.core.record import CONTROL_KEYS, STATE_KEYS

QUANTITIES = ("t",) + STATE_KEYS + CONTROL_KEYS


@dataclass
class Comparison:
    rounds_a: int
    rounds_b: int
    max_abs: dict[str, float] = field(default_factory=dict)  # quantity → max |a − b|
    problems: list[str] = field(default_factory=list)  # structural differences
    notes: list[str] = field(default_factory=list)  # what each store holds, when worth saying
    neighbour_rounds_differ: int = 0
    common_rounds: int = 0
    other_shape: set[str] = field(default_factory=set)  # quantities whose rows differ in shape

    def differs(self, tol: float = 0.0) -> bool:
        if self.problems or self.neighbour_rounds_differ:
            return True
        return any(not (d <= tol) for d in self.max_abs.values())


def _absdiff(a, b) -> float:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return math.inf
    if a.size == 0:
        return 0.0
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    if same.all():
        return 0.0
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.abs(a - b)
    d = np.where(same, 0.0, d)
    d = np.where(np.isfinite(d), d, math.inf)
    return float(d.max())


def _span(ks: np.ndarray) -> str:
    if len(ks) == 0:
        return "none"
    if len(ks) == 1:
        return f"k = {int(ks[0])}"
    step = int(ks[1] - ks[0])
    if np.all(np.diff(ks) == step):
        return f"k = {int(ks[0])}..{int(ks[-1])}" + (f" every {step}" if step != 1 else "")
    return f"k = {int(ks[0])}, {int(ks[1])}, ... {int(ks[-1])}"


def _rows(reader: RunReader, name: str, idx: np.ndarray) -> np.ndarray:
    """Rows ``idx`` (sorted) of one quantity: a slice when contiguous."""
    if len(idx) and idx[-1] - idx[0] == len(idx) - 1:
        return reader.array(name, int(idx[0]), int(idx[-1]) + 1)
    return reader.take(name, idx)


def compare_readers(A: RunReader, B: RunReader, block_rows: int | None = None) -> Comparison:
    kA, kB = A.array("k") if A.rounds else np.zeros(0, np.int64), B.array("k") if B.rounds else np.zeros(0, np.int64)
    cmp = Comparison(rounds_a=len(kA), rounds_b=len(kB))
    for name, r in (("A", A), ("B", B)):
        if not r.complete or r.rounds == 0 or r.log_every > 1:
            cmp.notes.append(f"{name} holds {r.describe()}")
    common, ia, ib = np.intersect1d(kA, kB, assume_unique=True, return_indices=True)
    cmp.common_rounds = len(common)
    only_a, only_b = np.setdiff1d(kA, kB), np.setdiff1d(kB, kA)
    if len(only_a) or len(only_b):
        cmp.problems.append(
            f"the runs hold different rounds: A {len(kA)}, B {len(kB)}; compared over the {len(common)} "
            f"they share ({_span(common)})"
            + (f"; only in A: {len(only_a)} ({_span(only_a)})" if len(only_a) else "")
            + (f"; only in B: {len(only_b)} ({_span(only_b)})" if len(only_b) else ""))
    if len(kA) == 0 or len(kB) == 0:
        empty = " and ".join(n for n, k in (("A", kA), ("B", kB)) if len(k) == 0)
        cmp.problems.append(f"{empty} hold{'s' if ' and ' not in empty else ''} no rounds: nothing to compare")
    qa, qb = set(A.quantities()) - {"k"}, set(B.quantities()) - {"k"}
    names = [q for q in QUANTITIES if q in qa | qb] + sorted((qa | qb) - set(QUANTITIES) - {"adjacency"})
    for q in names:
        cmp.max_abs[q] = 0.0
        if (q in qa) != (q in qb) and len(common):
            cmp.problems.append(f"'{q}' only in {'A' if q in qa else 'B'}")
            cmp.max_abs[q] = math.inf
    both = [q for q in names if q in qa and q in qb]
    unlike = _unlike(A, B)
    if unlike:  # runs of other scenarios: their numbers are not comparable round by round
        cmp.problems.append(f"the runs are not alike: {'; '.join(unlike)}")
    for q in list(both) + (["adjacency"] if "adjacency" in qa and "adjacency" in qb else []):
        sa, sb = A.stored(q).shape[1:], B.stored(q).shape[1:]
        if sa != sb:
            cmp.problems.append(f"'{q}' has rows of shape {sa} in A and {sb} in B")
            cmp.max_abs[q] = math.inf
            cmp.other_shape.add(q)
            if q in both:
                both.remove(q)
            qa.discard(q)
    adj = "adjacency" in qa and "adjacency" in qb
    if len(common):
        rows = block_rows or min(A.block_rows(both + ["adjacency"]), B.block_rows(both + ["adjacency"]))
        for s in range(0, len(common), rows):
            sa, sb = ia[s:s + rows], ib[s:s + rows]
            for q in both:
                cmp.max_abs[q] = max(cmp.max_abs[q], _absdiff(_rows(A, q, sa), _rows(B, q, sb)))
            if adj:
                ea, eb = _rows(A, "adjacency", sa), _rows(B, "adjacency", sb)
                if ea.shape != eb.shape:
                    cmp.neighbour_rounds_differ += len(sa)
                else:
                    cmp.neighbour_rounds_differ += int((ea != eb).reshape(len(sa), -1).any(axis=1).sum())
    fa, fb = A.final, B.final
    if (fa is None) != (fb is None):
        cmp.problems.append(f"the final state (end of the horizon) is only in {'A' if fa is not None else 'B'}")
    elif fa is not None:
        if int(fa["k"]) != int(fb["k"]):
            cmp.problems.append(f"final records at k = {int(fa['k'])} and {int(fb['k'])}")
        for q in sorted(set(fa) & set(fb) - {"k", "adjacency"} - cmp.other_shape):
            cmp.max_abs[q] = max(cmp.max_abs.get(q, 0.0), _absdiff(fa[q], fb[q]))
        if "adjacency" not in cmp.other_shape and not np.array_equal(fa.get("adjacency"), fb.get("adjacency")):
            cmp.neighbour_rounds_differ += 1
    return cmp


def _unlike(A: RunReader, B: RunReader) -> list[str]:
    """How two runs' set-ups differ in what makes their rounds comparable (flock size,
    coordinates, parameters, time step, stored rounds): none for two runs of one scenario."""
    out = []
    for key, what, unit in (("n_followers", "followers", ""), ("dof", "coordinates", ""),
                            ("n_params", "parameters", ""), ("dt_s", "dt", " s"), ("log_every", "log every", "")):
        va, vb = A.meta.get(key), B.meta.get(key)
        if va is not None and vb is not None and va != vb:
            out.append(f"{what} {va:g}{unit} in A, {vb:g}{unit} in B" if isinstance(va, float) or isinstance(vb, float)
                       else f"{what} {va}{unit} in A, {vb}{unit} in B")
    return out


def compare_runs(run_a: Path, run_b: Path) -> Comparison:
    # a missing or unreadable run: its StoreError (a RunError), which the CLI shows as one line
    return compare_readers(open_run(Path(run_a)), open_run(Path(run_b)))


def print_comparison(cmp: Comparison, tol: float, name_a: str = "A", name_b: str = "B") -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"A = {name_a}\nB = {name_b}", caption=f"tol = {tol:g}")
    t.add_column("quantity")
    t.add_column("max |A − B|", justify="right")
    t.add_column("", justify="left")
    for q, d in cmp.max_abs.items():
        if q in cmp.other_shape:
            t.add_row(q, "rows of another shape", "[red]differs")
            continue
        t.add_row(q, "0" if d == 0 else f"{d:.3e}", "ok" if d <= tol else "[red]differs")
    t.add_row("neighbours", f"{cmp.neighbour_rounds_differ} round(s) differ",
              "ok" if not cmp.neighbour_rounds_differ else "[red]differs")
    same_rounds = cmp.rounds_a == cmp.rounds_b == cmp.common_rounds
    t.add_row("rounds held", f"A {cmp.rounds_a}, B {cmp.rounds_b}, compared {cmp.common_rounds}",
              "ok" if same_rounds else "[red]differs")
    con = Console()
    con.print(t)
    for note in cmp.notes:
        con.print(f"[yellow]{note}")
    for p in cmp.problems:
        con.print(f"[red]{p}")
    con.print("[red]runs differ" if cmp.differs(tol) else "[green]runs agree" + (" bit for bit" if tol == 0 else ""))
