"""The paper's three simulations, run in full through the CLI (in-process, in parallel):
no collision and no edge of Ḡ(0) lost (Theorems 1–3), the run directory complete."""
import json
import subprocess
import sys

import numpy as np
import pytest

from zflock.core.scenario import load_scenario

CASES = ["paper-case-1", "paper-case-2", "paper-case-3"]


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("paper")
    procs = {}
    for case in CASES:
        out = root / case
        procs[case] = (out, subprocess.Popen(
            [sys.executable, "-m", "orchestrator", "run", case, "--inproc", "--quiet", "--rerun", "off",
             "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    try:
        for _case, (_out, p) in procs.items():
            text, _ = p.communicate(timeout=600)
            assert p.returncode == 0, text
    finally:
        for _, p in procs.values():
            if p.poll() is None:
                p.kill()
    return {case: out for case, (out, _) in procs.items()}


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_no_collision_and_no_initial_edge_lost(paper_runs, case):
    sc = load_scenario(case)
    summary = json.loads((paper_runs[case] / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["mode"] == "inproc"
    assert summary["rounds"] == sc.rounds
    assert summary["min_distance"] > sc.collision_distance_m
    assert summary["collision"] is False
    assert summary["edges_lost"] == []
    assert summary["edges_initial"] == [[0, 1], [1, 2], [1, 4], [2, 3], [3, 4]]
    # the summary agrees with the store: recompute min distance with zarr alone (a user's tool)
    import zarr

    g = zarr.open_group(str(paper_runs[case] / "store.zarr"), mode="r")
    q = np.concatenate([g["q"][:], g["final"]["q"][:]])
    q0 = np.concatenate([g["q0"][:], g["final"]["q0"][:]])
    pts = np.concatenate([q0[:, None], q], axis=1)
    d = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
    dmin = d[:, *np.triu_indices(pts.shape[1], 1)].min()
    assert dmin == pytest.approx(summary["min_distance"], rel=1e-12)
    for fig in ("trajectories.png", "velocity_errors.png", "distances.png", "adaptation.png"):
        assert (paper_runs[case] / fig).stat().st_size > 10_000


@pytest.mark.slow
def test_law_C_matches_velocities_and_law_A_lyapunov_decreases(paper_runs):
    s3 = json.loads((paper_runs["paper-case-3"] / "summary.json").read_text())
    assert s3["final_velocity_error"] < 0.01  # from 0.22 m/s at t = 0
    s1 = json.loads((paper_runs["paper-case-1"] / "summary.json").read_text())
    assert s1["lyapunov_max_increase"] <= 1e-6 * s1["lyapunov_initial"]
    assert s1["lyapunov_final"] < s1["lyapunov_initial"]
