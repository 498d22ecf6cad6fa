"""Law C and the example law on the same scenario (paper-case-3), side by side, through
zflock's Python API:

    python examples/consensus_law/compare_with_law_c.py [--duration S] [--out FIGURE.png]

writes docs/figures/consensus-vs-law-c.png by default: max_i ||q̇_i − q̇_0|| and the
smallest pair distance over time, for law C, the example law on its nominal mass, and the
example law on the true masses; and prints each run's summary figures.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE), str(ROOT)]  # this example law, and zflock from this tree

import numpy as np  # noqa: E402

import zflock  # noqa: E402


def series(result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t, max_i ||q̇_i − q̇_0|| and the smallest pair distance (followers and leader), per round."""
    a = result.arrays
    t, qd, qd0, q, q0 = (np.asarray(a[k]) for k in ("t", "qd", "qd0", "q", "q0"))
    ve = np.linalg.norm(qd - qd0[:, None, :], axis=-1).max(axis=1)
    pts = np.concatenate([q0[:, None, :], q], axis=1)
    d = np.linalg.norm(pts[:, :, None, :] - pts[:, None, :, :], axis=-1)
    iu = np.triu_indices(pts.shape[1], 1)
    return t, ve, d[:, iu[0], iu[1]].min(axis=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=None, help="override scenario.duration_s (default: 600 s)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "consensus-vs-law-c.png")
    args = ap.parse_args(argv)
    runs = {
        "law C (paper-case-3)": zflock.load("paper-case-3", duration_s=args.duration),
        "consensus, nominal mass 20 kg (example law)": zflock.load(HERE / "paper-case-3-consensus.toml",
                                                                   duration_s=args.duration),
        "consensus, the true masses": zflock.load(
            HERE / "paper-case-3-consensus.toml", duration_s=args.duration,
            overrides={f"followers.{i}.theta_hat0": [30.0 + 5 * i] for i in range(1, 5)}),
    }
    curves = {}
    for label, sc in runs.items():
        with zflock.run(sc) as result:
            s = result.summary
            print(f"{label}: final max ||q̇_i − q̇_0|| {s['final_velocity_error']:.4g} m/s, "
                  f"min distance {s['min_distance']:.1f} m, edges added {s['edges_added']}, lost {s['edges_lost']}, "
                  f"{s['rounds_per_s']:.0f} rounds/s")
            curves[label] = series(result)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for label, (t, ve, dmin) in curves.items():
        ax1.semilogy(t, ve, lw=1, label=label)
        ax2.plot(t, dmin, lw=1, label=label)
    ax1.set_ylabel("max_i ||q̇_i − q̇_0|| [m/s]")
    ax1.set_title("paper-case-3's scenario (sinusoidal leader, θ̂(0) = 20 kg): law C against the example law")
    ax1.title.set_fontsize(10)
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=8)
    ax2.axhline(runs["law C (paper-case-3)"].collision_distance_m, color="0.4", ls="--", lw=1,
                label="collision distance")
    ax2.set_ylabel("min pair distance [m]")
    ax2.set_xlabel("t [s]")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
