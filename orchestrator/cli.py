"""``zflock``: the command line (also ``python -m orchestrator``).

    zflock run SCENARIO [--inproc] [--out DIR] [--duration S] [--dt S] [--set F=V ...]
                        [--rerun save|spawn|serve|off|connect URL]
    zflock scenarios                  list the shipped scenarios
    zflock check SCENARIO             validate; graph at t = 0, λmin(H(0)), Theorem 2's bound
    zflock view RUN_DIR               replay a finished run into Rerun
    zflock compare RUN_A RUN_B        largest difference between two runs' logs
    zflock bench                      rounds per second, distributed / in-process / Zenoh floor
    zflock plant|leader|agent ...     start one role by hand (runs over several hosts)

Errors a user can fix (bad scenario, busy port, missing dependency) print one line and exit
with status 2; a run that fails mid-way exits 1 after writing what it logged.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

EXIT_USAGE = 2
EXIT_RUN_FAILED = 1


class CliError(Exception):
    """An error to print as one line (no traceback)."""


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a shipped scenario name (see `zflock scenarios`) or a TOML file")
    p.add_argument("--duration", type=float, metavar="S", help="override scenario.duration_s")
    p.add_argument("--dt", type=float, metavar="S", help="override scenario.dt_s (the round period)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any scenario field, e.g. law.gamma=0.05 or followers.2.theta=[40.0]")


def _overrides(args) -> list[str]:
    out = list(args.overrides)
    if args.duration is not None:
        out.append(f"scenario.duration_s={args.duration!r}")
    if args.dt is not None:
        out.append(f"scenario.dt_s={args.dt!r}")
    return out


def _load(args):
    from zflock.core.scenario import load_scenario

    overrides = _overrides(args)
    return load_scenario(args.scenario, overrides), overrides


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="zflock", description="Distributed adaptive flocking of Lagrange networks over Zenoh.")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run a scenario (distributed by default)")
    _scenario_args(p)
    p.add_argument("--inproc", action="store_true", help="run every role in this process (no Zenoh)")
    p.add_argument("--out", type=Path, metavar="DIR", help="run directory (default runs/<run id>)")
    p.add_argument("--rerun", nargs="+", default=["save"], metavar="MODE",
                   help="save (default: run.rrd in the run directory), spawn, serve, off, or connect URL")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--log-every", type=int, default=1, metavar="M",
                   help="store every M-th round only (long runs; the summary's metrics then come from those rounds)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a JSON5 Zenoh config merged into every process's")
    p.add_argument("--run-id", help="the run id (default: scenario name, time and a random suffix)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("scenarios", help="list the shipped scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("check", help="validate a scenario and print its graph at t = 0")
    _scenario_args(p)
    p.add_argument("--json", action="store_true", help="print the check as JSON")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("view", help="replay a finished run into Rerun")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--rerun", nargs="+", default=["save"], metavar="MODE", help="save (replay.rrd), spawn, serve or connect URL")
    p.set_defaults(func=cmd_view)

    try:
        from orchestrator import cli_roles
    except ImportError:  # pragma: no cover - the distributed runtime is part of the package
        cli_roles = None
    if cli_roles is not None:
        cli_roles.register(sub)
    return ap


def _rerun_mode(values: list[str]) -> tuple[str, str | None]:
    mode = values[0]
    if mode not in ("save", "spawn", "serve", "connect", "off"):
        raise CliError(f"--rerun {mode!r}: expected save, spawn, serve, off or connect URL")
    if mode == "connect":
        if len(values) != 2:
            raise CliError("--rerun connect needs the viewer's URL, e.g. --rerun connect rerun+http://127.0.0.1:9876/proxy")
        return mode, values[1]
    if len(values) != 1:
        raise CliError(f"--rerun {mode} takes no further argument, got {values[1:]}")
    return mode, None


class LiveMonitor:
    """The Rerun monitor fed with telemetry batches, each record annotated with the
    Lyapunov function V (metrics.LyapunovTracker) so that V is watched live too."""

    def __init__(self, monitor, sc):
        from orchestrator.metrics import LyapunovTracker

        self._monitor = monitor
        self._tracker = LyapunovTracker(sc)
        self.address = getattr(monitor, "address", None)

    def log_records(self, records: list[dict]) -> None:
        self._monitor.log_records(self._tracker.annotate(records))

    def event(self, text: str, level: str = "info") -> None:
        self._monitor.event(text, level)

    def serve_until_interrupted(self) -> None:
        self._monitor.flush()
        self._monitor.serve_until_interrupted()

    def close(self) -> None:
        self._monitor.close()


def make_monitor(values: list[str], run_dir: Path, meta: dict, sc):
    mode, url = _rerun_mode(values)
    if mode == "off":
        return None
    from orchestrator.monitor import Monitor, MonitorError

    try:
        mon = Monitor(mode, run_dir, meta, url=url)
    except MonitorError as exc:
        raise CliError(f"--rerun {mode}: {exc}") from None
    if getattr(mon, "address", None):
        print(f"rerun viewer: {mon.address}")
    return LiveMonitor(mon, sc)


class Progress:
    """A live progress line: round, simulated time, rounds per second."""

    def __init__(self, total_rounds: int, dt_s: float, enabled: bool):
        self.total, self.dt, self.enabled = total_rounds, dt_s, enabled
        self._p = None
        self._t0 = time.perf_counter()
        self._last = 0.0

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RP, TextColumn, TimeRemainingColumn

            self._p = RP(
                TextColumn("[bold]round"), MofNCompleteColumn(), BarColumn(),
                TextColumn("t = {task.fields[sim_t]:.1f} s"), TextColumn("{task.fields[rate]:.0f} rounds/s"),
                TimeRemainingColumn(), transient=False,
            )
            self._p.__enter__()
            self._task = self._p.add_task("run", total=self.total, sim_t=0.0, rate=0.0)
        return self

    def update(self, rounds_done: int) -> None:
        if self._p is None:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and rounds_done < self.total:
            return
        self._last = now
        rate = rounds_done / max(now - self._t0, 1e-9)
        self._p.update(self._task, completed=rounds_done, sim_t=rounds_done * self.dt, rate=rate)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)


def run_inproc_to_dir(sc, run_dir: Path, meta: dict, monitor=None, progress: bool = False) -> tuple[float, str | None]:
    """Run in-process into ``run_dir``; returns (wall seconds, error or None)."""
    from orchestrator.inproc import run_inproc
    from orchestrator.runlog import RunLogWriter, StoreError

    try:
        writer = RunLogWriter(run_dir, meta)
    except StoreError as exc:
        raise CliError(str(exc)) from None
    batch: list[dict] = []
    batch_rounds = sc.runtime.telemetry_batch_rounds
    error = None

    def sink(rec: dict) -> None:
        writer.write(rec)
        if monitor is not None:
            batch.append(rec)
            if len(batch) >= batch_rounds or rec["final"]:
                monitor.log_records(batch)
                batch.clear()

    t0 = time.perf_counter()
    try:
        with Progress(sc.rounds, sc.dt_s, progress) as prog:
            run_inproc(sc, sink, on_round=prog.update)
    except KeyboardInterrupt:
        error = "interrupted"
    except StoreError as exc:  # a full disk, an unwritable directory: the rounds flushed stay readable
        error = str(exc)
    finally:
        wall = time.perf_counter() - t0
        try:
            writer.close()
        except StoreError as exc:
            error = error or str(exc)
        if monitor is not None and batch:
            monitor.log_records(batch)
    return wall, error


def cmd_run(args) -> int:
    from orchestrator.runner import default_run_dir, finalize, make_meta, new_run_id, prepare_run_dir

    sc, overrides = _load(args)
    rerun_mode, _ = _rerun_mode(args.rerun)  # validate before starting anything
    if not args.inproc:
        from orchestrator.cli_roles import zenoh_options_from_run_args

        zenoh_options_from_run_args(args)  # a bad --zenoh-config fails before the run directory exists
    run_id = args.run_id or new_run_id(sc)
    run_dir = prepare_run_dir(args.out or default_run_dir(run_id), sc)
    mode = "inproc" if args.inproc else "distributed"
    if args.log_every < 1:
        raise CliError(f"--log-every {args.log_every}: need a whole number >= 1")
    meta = make_meta(sc, mode, run_id, overrides, log_every=args.log_every)
    monitor = make_monitor(args.rerun, run_dir, meta, sc)
    error = None
    try:
        if args.inproc:
            wall, error = run_inproc_to_dir(sc, run_dir, meta, monitor, progress=not args.quiet)
        else:
            from orchestrator.cli_roles import run_distributed_from_cli

            wall, error = run_distributed_from_cli(args, sc, run_dir, run_id, meta, monitor)
    finally:
        if monitor is not None:
            try:
                monitor.event("run finished" if error is None else f"run failed: {error}", "info" if error is None else "error")
                if rerun_mode == "serve" and error is None:
                    print(f"the run is over; the web viewer stays up at {monitor.address} — Ctrl-C to stop it")
                    monitor.serve_until_interrupted()
            finally:
                monitor.close()
    summary = finalize(run_dir, sc, mode, wall, error, make_figures=not args.no_figures)
    _print_summary(summary, run_dir)
    for key in ("store_error", "summary_error"):
        if summary.get(key):
            print(f"zflock: {summary[key]}", file=sys.stderr)
    if error is not None:
        print(f"zflock: run failed: {error} (logs up to round {summary['rounds']} are in {run_dir})", file=sys.stderr)
        return EXIT_RUN_FAILED
    return 0


def _print_summary(summary: dict, run_dir: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{summary['scenario']} ({summary['mode']})", show_header=False)
    rows = [
        ("status", summary["status"]),
        ("rounds", f"{summary['rounds']} × dt {summary['dt']} s = {summary['duration_s']:.1f} s"),
        ("wall time", f"{summary['wall_s']:.2f} s ({summary['rounds_per_s'] or 0:.0f} rounds/s)"),
    ]
    if "final_velocity_error" in summary:
        rows += [
            ("final max ||q̇_i − q̇_0||", f"{summary['final_velocity_error']:.3e} m/s"),
            ("min pair distance", f"{summary['min_distance']:.2f} m"),
            ("edges at t = 0", str(summary["edges_initial"])),
            ("edges added", str(summary["edges_added"])),
            ("edges lost", str(summary["edges_lost"])),
        ]
    rows.append(("run directory", str(run_dir)))
    for k, v in rows:
        t.add_row(k, v)
    Console().print(t)


def cmd_scenarios(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from zflock.core.scenario import load_scenario, scenario_names

    t = Table("name", "law", "followers", "leader", "duration [s]", "dt [s]", "description")
    for name in scenario_names():
        sc = load_scenario(name)
        t.add_row(name, sc.law.kind, str(sc.n_followers), sc.leader.kind, f"{sc.duration_s:g}", f"{sc.dt_s:g}", sc.description)
    Console().print(t)
    return 0


def cmd_check(args) -> int:
    from orchestrator.metrics import graph_check

    sc, overrides = _load(args)
    chk = graph_check(sc)
    chk.update({"scenario": sc.name, "law": sc.law.kind, "followers": sc.n_followers, "rounds": sc.rounds, "digest": sc.digest})
    if args.json:
        print(json.dumps(chk, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{sc.name}: valid ({sc.n_followers} followers, law {sc.law.kind}, {sc.rounds} rounds)", show_header=False)
    t.add_row("edges of Ḡ(0) [j, i]", str(chk["edges_initial"]))
    t.add_row("λmin(H(0))", f"{chk['lambda_min_H0']:.4f}")
    t.add_row("leader reaches every follower", "yes" if chk["leader_reaches_all"] else "NO — the theorems do not apply")
    t.add_row("min distance at t = 0", f"{chk['min_distance_m']:.2f} m")
    t.add_row("sup ||q̈_0||", f"{chk['leader_max_accel_m_s2']:.4e} m/s²")
    t.add_row("σ_l = √n · sup ||q̈_0||", f"{chk['sigma_l']:.4e}")
    t.add_row("Theorem 2 bound max{σ_l, σ_l/√λmin(H(0))}", f"{chk['theorem2_alpha_bound']:.4e}")
    if sc.law.kind == "B":
        ok = "satisfies" if chk["alpha_satisfies_theorem2"] else "does NOT satisfy"
        t.add_row("law B α", f"{sc.law.alpha} ({ok} the bound)")
    Console().print(t)
    return 0


def cmd_view(args) -> int:
    from orchestrator.replay import replay_run

    from orchestrator.runlog import StoreError, open_run

    mode, url = _rerun_mode(args.rerun)
    try:
        reader = open_run(args.run_dir)
    except StoreError as exc:
        raise CliError(str(exc)) from None
    if reader.rounds == 0 and reader.final is None:
        raise CliError(f"{args.run_dir}: the store holds no rounds: nothing to replay")
    print(f"{args.run_dir}: {reader.describe()}")
    out = replay_run(args.run_dir, mode=mode, url=url)
    if out:
        print(f"recording written to {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from zflock.core.scenario import ScenarioError

    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CliError, ScenarioError) as exc:
        print(f"zflock: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as exc:
        print(f"zflock: missing dependency '{exc.name}': install the package with `pip install -e .`", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("zflock: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
