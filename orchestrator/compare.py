"""Compare two runs' logs: the largest absolute difference per logged quantity.

    zflock compare RUN_A RUN_B [--tol 0]

Both runs' ``log.msgpack`` records are read (orchestrator/runlog.py) and matched by round
k.  For every quantity of the record (t, q, qd, q0, qd0, qdd0, u, v, v_dot, s, theta_hat,
alpha, beta, and the optional fault keys delivered, dropped, delayed, noisy, saturated,
u_applied where either run has them) the largest |a − b| over all rounds is reported; ``neighbours`` are compared
as sets (the count of rounds where any follower's neighbour set differs).  The runs
differ when any difference exceeds ``tol``, when a quantity is missing or has another
shape, or when the rounds logged are not the same (a non-finite value counts as infinite
difference unless both runs hold the same one).  With ``tol = 0`` "equal" means bit for
bit: every float64 identical.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchestrator.runlog import read_records
from zflock.core.record import CONTROL_KEYS, OPTIONAL_KEYS, STATE_KEYS

QUANTITIES = ("t",) + STATE_KEYS + CONTROL_KEYS


@dataclass
class Comparison:
    rounds_a: int
    rounds_b: int
    max_abs: dict[str, float] = field(default_factory=dict)  # quantity → max |a − b|
    problems: list[str] = field(default_factory=list)  # structural differences
    neighbour_rounds_differ: int = 0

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


def compare_records(recs_a: list[dict], recs_b: list[dict]) -> Comparison:
    cmp = Comparison(rounds_a=sum(1 for r in recs_a if not r.get("final")),
                     rounds_b=sum(1 for r in recs_b if not r.get("final")))
    by_a = {(r["k"], bool(r.get("final"))): r for r in recs_a}
    by_b = {(r["k"], bool(r.get("final"))): r for r in recs_b}
    only_a = sorted(set(by_a) - set(by_b))
    only_b = sorted(set(by_b) - set(by_a))
    if only_a:
        cmp.problems.append(f"{len(only_a)} record(s) only in A (first k = {only_a[0][0]})")
    if only_b:
        cmp.problems.append(f"{len(only_b)} record(s) only in B (first k = {only_b[0][0]})")
    # the optional fault keys (zflock/core/record.py) count where either run has them
    quantities = QUANTITIES + tuple(q for q in OPTIONAL_KEYS
                                    if any(q in r for r in recs_a) or any(q in r for r in recs_b))
    for q in quantities:
        cmp.max_abs[q] = 0.0
    for key in sorted(set(by_a) & set(by_b)):
        ra, rb = by_a[key], by_b[key]
        for q in quantities:
            in_a, in_b = q in ra, q in rb
            if not in_a and not in_b:
                continue
            if in_a != in_b:
                cmp.problems.append(f"'{q}' missing in {'B' if in_a else 'A'} at k = {key[0]}")
                cmp.max_abs[q] = math.inf
                continue
            cmp.max_abs[q] = max(cmp.max_abs[q], _absdiff(ra[q], rb[q]))
        na = [sorted(map(int, x)) for x in ra.get("neighbours", [])]
        nb = [sorted(map(int, x)) for x in rb.get("neighbours", [])]
        if na != nb:
            cmp.neighbour_rounds_differ += 1
    return cmp


def compare_runs(run_a: Path, run_b: Path) -> Comparison:
    for d in (run_a, run_b):
        if not (Path(d) / "log.msgpack").exists():
            raise FileNotFoundError(f"{d}: not a run directory (no log.msgpack)")
    return compare_records(read_records(Path(run_a)), read_records(Path(run_b)))


def print_comparison(cmp: Comparison, tol: float, name_a: str = "A", name_b: str = "B") -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{name_a} vs {name_b}", caption=f"tol = {tol:g}")
    t.add_column("quantity")
    t.add_column("max |A − B|", justify="right")
    t.add_column("", justify="left")
    for q, d in cmp.max_abs.items():
        t.add_row(q, "0" if d == 0 else f"{d:.3e}", "ok" if d <= tol else "[red]differs")
    t.add_row("neighbours", f"{cmp.neighbour_rounds_differ} round(s) differ",
              "ok" if not cmp.neighbour_rounds_differ else "[red]differs")
    t.add_row("rounds", f"{cmp.rounds_a} / {cmp.rounds_b}", "ok" if not cmp.problems else "[red]differs")
    con = Console()
    con.print(t)
    for p in cmp.problems:
        con.print(f"[red]{p}")
    con.print("[red]runs differ" if cmp.differs(tol) else "[green]runs agree" + (" bit for bit" if tol == 0 else ""))
