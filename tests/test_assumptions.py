"""A scenario that breaks an assumption of the paper's theorems is flagged: `check` names
each broken assumption (and exits 1 with --strict), `run` warns and summary.json keeps it."""
import json
import os

import numpy as np
import pytest

from conftest import make_scenario, zflock
from zflock.analysis.metrics import graph_check, theorem_assumptions
from zflock.core.graph import adjacency, lambda_min_H

# paper-case-3's follower 4 moved out of every other agent's range (R = 200 m): the leader
# has no path to it; follower 2 moved 2 m from follower 1 (collision distance 5 m)
ISOLATED = "followers.4.q0_m=[-600.0, -100.0, 0.0]"
CRAMMED = "followers.2.q0_m=[-78.0, 90.0, 0.0]"
WIDE = dict(os.environ, COLUMNS="400")  # tables unwrapped, one row a line


def test_the_shipped_scenarios_break_only_what_the_paper_says():
    for case in ("paper-case-1", "paper-case-3"):
        a = theorem_assumptions(make_scenario(case))
        assert a["warnings"] == [] and all(a["holds"].values()), a
    a = theorem_assumptions(make_scenario("paper-case-2"))  # α = 0.04 below its own bound 0.0485
    assert a["theorem"] == "Theorem 2 (law B)" and a["holds"]["alpha_above_theorem2_bound"] is False
    assert len(a["warnings"]) == 1 and "law.alpha" in a["warnings"][0] and "0.04851" in a["warnings"][0]
    assert theorem_assumptions(make_scenario("paper-case-2", ["law.alpha=0.08"]))["warnings"] == []


def test_a_follower_out_of_everyones_range_is_named():
    sc = make_scenario("paper-case-3", [ISOLATED])
    A = adjacency(np.vstack([f.q0_m for f in sc.followers]), sc.leader.q0_m, sc.sensing_radius_m)
    assert lambda_min_H(A) == pytest.approx(0.0, abs=1e-12)  # H(0) is singular: Lemma 1 fails
    chk = graph_check(sc)
    assert chk["leader_reaches_all"] is False and chk["followers_unreached"] == [4]
    a = chk["assumptions"]
    assert a["holds"]["leader_reaches_all"] is False
    assert len(a["warnings"]) == 1 and "follower 4 is out of range" in a["warnings"][0]


def test_agents_closer_than_the_collision_distance_are_named():
    a = theorem_assumptions(make_scenario("paper-case-3", [CRAMMED]))
    assert a["holds"]["no_collision_at_t0"] is False
    text = [w for w in a["warnings"] if "collision" in w]
    assert len(text) == 1 and "follower 1 and follower 2 start 2 m apart" in text[0]


def test_law_a_needs_a_constant_velocity_leader_and_p2():
    sc = make_scenario("paper-case-1", tables={"leader": {
        "kind": "sinusoid", "q0_m": [-80.0, 200.0, 0.0], "amplitude_m_s": [0.1, 0.1, 0.0],
        "offset_m_s": [0.0, 0.0, 0.2], "period_s": 60.0}})
    assert theorem_assumptions(sc)["holds"]["leader_constant_velocity"] is False
    damped = make_scenario("paper-case-1", ["init.theta_hat0=[20.0, 0.0]"] + [
        f"followers.{i}.theta=[{30 + 5 * i}.0, 1.0]" for i in range(1, 5)],
                           tables={"model": {"kind": "damped_point_mass"}})
    assert theorem_assumptions(damped)["holds"]["model_satisfies_P2"] is False


@pytest.mark.slow
def test_check_flags_each_broken_assumption_and_strict_fails(tmp_path):
    r = zflock("check", "paper-case-3", "--set", ISOLATED, "--set", CRAMMED, env=WIDE)
    assert r.returncode == 0, r.stderr
    assert "2 assumption(s) of Theorem 3 (law C) broken" in r.stdout
    rows = [ln for ln in r.stdout.splitlines() if "assumption broken" in ln]
    assert len(rows) == 2 and "followers 3, 4 are out of range" in rows[0] and "start 2 m apart" in rows[1]
    r = zflock("check", "paper-case-3", "--set", ISOLATED, "--strict")
    assert r.returncode == 1 and "1 assumption(s) of Theorem 3 (law C) broken" in r.stderr
    r = zflock("check", "paper-case-3", "--strict", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["assumptions"]["warnings"] == []
    assert zflock("check", "paper-case-2", "--strict").returncode == 1  # the paper's α below its bound


@pytest.mark.slow
def test_run_warns_and_records_the_broken_assumptions(tmp_path):
    out = tmp_path / "run"
    r = zflock("run", "paper-case-3", "--inproc", "--quiet", "--rerun", "off", "--no-figures", "--duration", "1",
               "--set", ISOLATED, "--out", str(out))
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("zflock: warning:")]
    assert len(warnings) == 1 and "follower 4" in warnings[0] and "Theorem 3" in warnings[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok"
    assert summary["assumptions"]["holds"]["leader_reaches_all"] is False
    assert summary["assumptions"]["warnings"] == [warnings[0].removeprefix("zflock: warning: ")]


def test_check_summarises_a_long_edge_list():
    """At 200 followers Ḡ(0) has ~900 edges: the table shows a count and the first few."""
    r = zflock("check", "swarm-16", env=WIDE)
    assert r.returncode == 0, r.stderr
    n_edges = len(graph_check(make_scenario("swarm-16"))["edges_initial"])
    assert n_edges > 20
    row = [ln for ln in r.stdout.splitlines() if "edges of" in ln][0]
    assert f"{n_edges}: [0, 2], [0, 3]" in row and f"and {n_edges - 8} more" in row
    assert row.count("[") < 12  # not the whole list
