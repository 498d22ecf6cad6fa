"""Where a round's wall time goes, the bare floor's and the distributed run's, side by side.

    python benchmarks/round_timeline.py [--followers 4] [--rounds 4000] [--keep DIR]

It copies this source tree (its git-tracked files and built kernels) to a temporary
directory, inserts time stamps (``time.monotonic_ns``, the same clock in every process of
the host) at a few points of the round — the plant's (and the floor hub's) last answer
and its measurements' puts, each follower's (and echo's) measurement and its answer's put,
the plant's round between them — runs ``zflock bench`` of both modes in that copy, and
prints the median of each segment over the rounds after the first 600.  The production
code has no stamps: they exist only in the copy, by text replacement at anchors this
script names (it stops, naming the anchor, if the code around one has changed).

Segments (µs, from the start of round k's first put unless said):

    puts                 the N measurement puts
    first / last meas    the first and last follower's callback on its measurement
    follower compute     measurement callback → its answer's put (mean over followers)
    follower put         its answer's put
    first / last answer  the plant's callback on the first and last answer
    last answer → puts   the plant's serial path: the last answer → round k + 1's first put
                         (for the run: the round's opening, the step and sensing, the
                         messages encoded)
    round                first put of round k → first put of round k + 1

A stamp costs ≈ 0.3 µs.  On a 2-core machine most of a run's round is CPU contention (the
followers woken by the puts compete with the plant and each other): see
benchmarks/README.md, phase F, for what these figures showed.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STAMPS_MODULE = '''"""Time stamps of benchmarks/round_timeline.py (only in its copy of the tree)."""
import json, os, time
_ns = time.monotonic_ns
buf = []
def st(code):
    buf.append((_ns(), code))
def dump(tag):
    d = os.environ.get("ZFLOCK_TIMELINE_DIR")
    if d and buf:
        with open(os.path.join(d, f"{tag}-{os.getpid()}.json"), "w") as f:
            json.dump(buf, f)
'''

IMPORT = "from __future__ import annotations\n"
STAMPED_IMPORT = IMPORT + "from zflock._timeline import st as _st, dump as _dump\n"

# (file, anchor, replacement): each anchor must occur exactly once
EDITS = [
    ("plant/process.py", "        lock = self._lock\n        if not self._closing",
     "        _st('R')\n        lock = self._lock\n        if not self._closing"),
    ("plant/process.py", "        self._putting = (time.monotonic(), self._meas_key)\n",
     "        self._putting = (time.monotonic(), self._meas_key)\n        _st('C')\n"),
    ("plant/process.py", "        self._putting = None\n        feed = self._feed",
     "        self._putting = None\n        _st('D')\n        feed = self._feed"),
    ("plant/intake.py",
     "        r = self.round\n        if r is None or self.abort is not None:\n            return False\n",
     "        _st('A')\n        r = self.round\n        if r is None or self.abort is not None:\n"
     "            return False\n"),
    ("plant/process.py", "    def run(self) -> int:\n",
     "    def run(self) -> int:\n        try:\n            return self._run_stamped()\n        finally:\n"
     "            _dump('plant')\n\n    def _run_stamped(self) -> int:\n"),
    ("zflock/net/roleproc.py",
     "        if self.done is not None or not self.started or self.stop is not None or self.joining:\n",
     "        _st('E')\n"
     "        if self.done is not None or not self.started or self.stop is not None or self.joining:\n"),
    ("zflock/net/roleproc.py", "        self.pub.put(reply)\n        self._answered(hk, payload, k)\n",
     "        _st('F')\n        self.pub.put(reply)\n        _st('G')\n        self._answered(hk, payload, k)\n"),
    ("agent/process.py", "def _run(ns) -> int:\n",
     "def _run(ns) -> int:\n    try:\n        return _run_stamped(ns)\n    finally:\n        _dump('agent')\n\n\n"
     "def _run_stamped(ns) -> int:\n"),
    ("orchestrator/bench/floor.py", "                if key.startswith(ctrl_head):\n                    got += 1\n",
     "                if key.startswith(ctrl_head):\n                    _st('A')\n                    got += 1\n"),
    ("orchestrator/bench/floor.py", "            for p in pubs:\n                p.put(meas_payload)\n            ask(",
     "            _st('C')\n            for p in pubs:\n                p.put(meas_payload)\n"
     "            _st('D')\n            ask("),
    ("orchestrator/bench/floor.py", "        wall = time.perf_counter() - t0\n",
     "        wall = time.perf_counter() - t0\n        _dump('hub')\n"),
    ("orchestrator/bench/floor.py", "            _spin(work_us)\n            pub.put(answer)\n",
     "            if ns.id:\n                _st('E')\n            _spin(work_us)\n"
     "            if ns.id:\n                _st('F')\n"
     "            pub.put(answer)\n            if ns.id:\n                _st('G')\n"),
    ("orchestrator/bench/floor.py", "        sys.stdout.write(json.dumps({\"peak_rss_mb\"",
     "        if ns.id:\n            _dump('echo')\n        sys.stdout.write(json.dumps({\"peak_rss_mb\""),
]
STAMPED_FILES = sorted({f for f, _, _ in EDITS})


def stamped_copy(dest: Path) -> None:
    """This tree's tracked files and built kernels in ``dest``, with the stamps."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    files += [str(p.relative_to(ROOT)) for p in [*(ROOT / "zflock" / "core").glob("_kernels*.so"),
                                                 *(ROOT / "zflock" / "net").glob("_codec*.so")]]
    for rel in files:
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    (dest / "zflock" / "_timeline.py").write_text(STAMPS_MODULE)
    for rel in STAMPED_FILES:
        text = (dest / rel).read_text()
        if text.count(IMPORT) != 1:
            sys.exit(f"round_timeline: {rel} has no single `{IMPORT.strip()}` line to put the stamps' import after")
        text = text.replace(IMPORT, STAMPED_IMPORT)
        for f, anchor, new in EDITS:
            if f == rel:
                if text.count(anchor) != 1:
                    sys.exit(f"round_timeline: the anchor {anchor.strip()[:60]!r}… occurs {text.count(anchor)} "
                             f"times in {rel} (the code changed: update EDITS)")
                text = text.replace(anchor, new)
        (dest / rel).write_text(text)


def load(out: Path, tag: str) -> list:
    return [json.loads(Path(f).read_text()) for f in sorted(glob.glob(str(out / f"{tag}-*.json")))]


def series(events: list, code: str):
    import numpy as np

    return np.array([t for t, c in events if c == code], dtype=np.int64)


def segments(hub: list, followers: list[list], skip: int = 600) -> dict:
    """Per-round segments (ns) of one mode, as the module docstring lists them."""
    import numpy as np

    C, D, A = series(hub, "C"), series(hub, "D"), series(hub, "A")
    E = [series(f, "E") for f in followers]
    F = [series(f, "F") for f in followers]
    G = [series(f, "G") for f in followers]
    n = len(followers)
    rows = {k: [] for k in ("puts", "first meas", "last meas", "follower compute", "follower put", "first answer",
                            "last answer", "last answer → puts", "round")}
    for k in range(skip, len(C) - 2):
        c0, c1 = C[k], C[k + 1]
        a = A[(A >= c0) & (A < c1)]
        got = []
        for e, f, g in zip(E, F, G):
            j = np.searchsorted(e, c0)
            if j >= len(e) or e[j] >= c1:
                break
            jf = np.searchsorted(f, e[j])
            if jf >= len(f) or jf >= len(g):
                break
            got.append((e[j] - c0, f[jf] - e[j], g[jf] - f[jf]))
        if len(a) != n or len(got) != n:
            continue  # a round the stamps do not cover whole (the first, the last, a general-path message)
        es, comp, put = zip(*got)
        for key, v in (("puts", D[k] - c0), ("first meas", min(es)), ("last meas", max(es)),
                       ("follower compute", np.mean(comp)), ("follower put", np.mean(put)),
                       ("first answer", a[0] - c0), ("last answer", a[-1] - c0), ("last answer → puts", c1 - a[-1]),
                       ("round", c1 - c0)):
            rows[key].append(v)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=4000)
    ap.add_argument("--keep", type=Path, help="keep the stamped copy and the stamps here")
    ns = ap.parse_args(argv)
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    work = ns.keep or Path(tempfile.mkdtemp(prefix="zflock-timeline-"))
    tree, out = work / "tree", work / "stamps"
    for d in (tree, out):
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
    stamped_copy(tree)
    env = {**os.environ, "PYTHONPATH": str(tree), "ZFLOCK_TIMELINE_DIR": str(out)}
    cmd = [sys.executable, "-m", "orchestrator", "bench", "--followers", str(ns.followers), "--rounds", str(ns.rounds),
           "--modes", "zenoh-floor", "distributed"]
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout + done.stderr)
        return done.returncode
    hub, plant, echoes, agents = (load(out, tag) for tag in ("hub", "plant", "echo", "agent"))
    if len(hub) != 1 or len(plant) != 1 or len(echoes) != ns.followers or len(agents) != ns.followers:
        sys.exit(f"round_timeline: stamps of {len(hub)} hub, {len(plant)} plant, {len(echoes)} echo and "
                 f"{len(agents)} follower processes in {out}, expected 1, 1, {ns.followers}, {ns.followers}")
    modes = {"zenoh-floor": segments(hub[0], echoes), "distributed": segments(plant[0], agents)}
    table = Table(title=f"round timeline, {ns.followers} followers: median µs (p25–p75), rounds after the first 600")
    table.add_column("segment")
    for mode, rows in modes.items():
        table.add_column(f"{mode} ({len(rows['round'])} rounds)", justify="right")
    for key in modes["distributed"]:
        cells = []
        for rows in modes.values():
            v = np.array(rows[key], dtype=float) / 1e3
            cells.append(f"{np.median(v):.1f} ({np.percentile(v, 25):.1f}–{np.percentile(v, 75):.1f})"
                         if len(v) else "—")
        table.add_row(key, *cells)
    Console().print(table)
    if ns.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
