"""The impairment study's script (benchmarks/robustness.py): its edges-lost metric against
hand-built graphs and the graph module's own edge list, and its quick path as a function
of its seed (same seed → the same table, byte for byte; another seed → other drops, the
deterministic rows unchanged)."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from zflock.core.graph import edge_set

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rb():
    path = ROOT / "benchmarks" / "robustness.py"
    spec = importlib.util.spec_from_file_location("zflock_robustness_study", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


def _adjacency(n: int, edges) -> np.ndarray:
    """(n, n+1) bool from undirected (j, i) pairs, 0 = leader: row i−1 hears column j."""
    A = np.zeros((n, n + 1), dtype=bool)
    for j, i in edges:
        A[i - 1, j] = True
        if j > 0:
            A[j - 1, i] = True
    return A


def test_undirected_edges_are_the_graph_modules_edge_set(rb):
    rng = np.random.default_rng(3)
    n = 5
    every = [(0, i) for i in range(1, n + 1)] + [(j, i) for i in range(1, n + 1) for j in range(1, i)]
    for _ in range(20):
        edges = [e for e in every if rng.random() < 0.5]
        A = _adjacency(n, edges)
        flags = rb.undirected_edges(A)[0]
        # order of the flags: the n leader edges (0, i), then follower pairs (a, b), a < b, upper triangle
        order = [(0, i) for i in range(1, n + 1)] + [(a, b) for a in range(1, n + 1) for b in range(a + 1, n + 1)]
        got = {e for e, on in zip(order, flags) if on}
        assert got == edge_set(A) == set(edges)


def test_edges_lost_against_a_hand_built_unimpaired_graph(rb):
    n = 3
    base = np.stack([_adjacency(n, [(0, 1), (1, 2), (2, 3)])] * 4)  # 3 edges in each of 4 rounds
    run = base.copy()
    run[1] = _adjacency(n, [(0, 1), (2, 3)])  # round 1: (1, 2) missing
    run[3] = _adjacency(n, [(0, 1), (0, 3), (2, 3)])  # the end: (1, 2) missing, (0, 3) gained
    lost = rb.edges_lost_against(base, run)
    assert lost == {"end": 1, "gained_end": 1, "edge_rounds": 2 / 12}
    assert rb.edges_lost_against(base, base) == {"end": 0, "gained_end": 0, "edge_rounds": 0.0}
    # an edge the impaired run has and the unimpaired one lacks is a gain, never a loss
    assert rb.edges_lost_against(run, base)["end"] == 1 and rb.edges_lost_against(run, base)["gained_end"] == 1
    with pytest.raises(ValueError):
        rb.edges_lost_against(base, run[:3])


def _csv(rb, tmp_path, name, seed, figures=None, families="drop,u_max"):
    out = tmp_path / name
    args = ["--quick", "--cases", "paper-case-3", "--duration", "1.5", "--families", families, "--workers", "1",
            "--seed", str(seed), "--csv", str(out)]
    args += ["--figures", str(figures)] if figures is not None else ["--no-figures"]
    assert rb.main(args) == 0
    return out.read_text()


@pytest.mark.slow
def test_the_quick_path_is_a_function_of_its_seed(rb, tmp_path, capsys):
    first = _csv(rb, tmp_path, "a.csv", 5, figures=tmp_path / "fig")
    assert _csv(rb, tmp_path, "b.csv", 5) == first  # same seed: the same table, byte for byte
    other = _csv(rb, tmp_path, "c.csv", 6, families="drop")
    capsys.readouterr()
    import csv
    import io

    rows = {s: list(csv.DictReader(io.StringIO(text))) for s, text in ((5, first), (6, other))}
    fams = [r["family"] for r in rows[5]]
    assert fams == ["none", "drop", "drop", "drop", "burst", "u_max", "u_max", "u_max"]
    assert [r["family"] for r in rows[6]] == fams[:5]
    assert rows[6][0] == rows[5][0]  # the unimpaired run draws nothing: the same row
    for a, b in zip(rows[5][1:5], rows[6][1:]):  # another seed, other draws
        assert a["seed"] == "5" and b["seed"] == "6"
        assert a["drop_rate"] != b["drop_rate"] and a["vel_err_end_m_s"] != b["vel_err_end_m_s"]
    base, u2, u1, u05 = rows[5][0], rows[5][5], rows[5][6], rows[5][7]
    # 2× and 1× the unimpaired run's largest |u_c| never clip it: that run, number for number
    for row in (u2, u1):
        assert float(row["saturated_frac"]) == 0.0
        for col in ("vel_err_end_m_s", "min_distance_m", "V_end_over_V0", "V_max_rise"):
            assert row[col] == base[col], col
    assert float(u05["saturated_frac"]) > 0 and u05["vel_err_end_m_s"] != base["vel_err_end_m_s"]
    drops = [float(r["drop_rate"]) for r in rows[5][1:4]]
    assert drops == sorted(drops) and 0 < drops[0] < drops[2]  # p = 0.1 < 0.3 < 0.5
    for name in ("velocity-error", "min-distance", "time"):
        assert (tmp_path / "fig" / f"robustness-{name}.png").stat().st_size > 10_000
