"""``zflock``: the command line (also ``python -m orchestrator``).

    zflock run SCENARIO [--inproc] [--out DIR [--overwrite]] [--duration S] [--dt S] [--set F=V ...]
                        [--rerun save|spawn|serve|off|connect URL] [--pace X] [--start-paused]
                      (on a terminal: space pauses and resumes, n steps a round, s a simulated
                      second, + and - double and halve the pace: orchestrator/run/console.py)
    zflock scenarios                  list the shipped scenarios
    zflock sweep SCENARIO --grid F=V1,V2 [--grid ...] [--seeds K] [--workers W] --out DIR
                 [--mode distributed --cluster ADDRESS [--place ROLE=HOST ...]]
                                      a grid of runs on Dask into one table (results.parquet)
    zflock check SCENARIO [--strict]  validate; graph at t = 0, λmin(H(0)), the theorem's assumptions
    zflock view RUN_DIR               replay a finished run into Rerun
    zflock compare RUN_A RUN_B        largest difference between two runs' logs
    zflock bench                      rounds per second, distributed / in-process / Zenoh floor
    zflock plant|leader|agent ...     start one role by hand (runs over several hosts)

Exit status:

    0    done
    1    a run that failed mid-way (after writing what it logged); ``check --strict`` on a
         scenario that breaks an assumption of the theorem for its law
    2    an error a user can fix (bad scenario or argument, a run directory that cannot be
         used, busy port, missing dependency, full disk), printed as one line
    70   an internal error (a bug), printed as one line naming the file its traceback went
         to (the run directory's logs/traceback.txt, or a temporary file)
    130  interrupted by Ctrl-C (SIGINT); 143 by SIGTERM (128 + the signal, as shells do)

(zflock/errors.py holds the table, and the errors: this module catches every ``ZflockError``
in one place, ``main``, and prints it as one line naming the flags: ``user_message``.)
"""
from __future__ import annotations

import argparse
import ast
import errno
import json
import re
import shlex
import sys
from pathlib import Path

from zflock.errors import EXIT_FAILED as EXIT_RUN_FAILED
from zflock.errors import EXIT_INTERNAL, EXIT_SIGINT as EXIT_INTERRUPTED, EXIT_USAGE  # noqa: F401 - tests use them
from zflock.errors import FLAGS, SWITCHES, CliError, UsageError, ZflockError, exit_status, flag_of  # noqa: F401

# --------------------------------------------------------------------------- errors as one line


def _typed(value) -> str:
    """A value as it would be typed after its flag (``spawn``, ``0``, ``'a b'``)."""
    if isinstance(value, (list, tuple)):
        return " ".join(_typed(v) for v in value)
    return shlex.quote(str(value)) if isinstance(value, (str, Path)) else repr(value)


_REFERENCE = re.compile(r"(?<![\w.'\"-])(" + "|".join(sorted(FLAGS, key=len, reverse=True))
                        + r")=(True|False|None|'[^']*'|\"[^\"]*\"|[\w.+-]+)")
"""Another parameter named in a message as a keyword argument: ``pass overwrite=True``."""


def _flag_for(name: str, literal: str) -> str:
    try:
        value = ast.literal_eval(literal)
    except (ValueError, SyntaxError):
        value = literal  # a placeholder: log_every=M
    if name in SWITCHES and SWITCHES[name] == value and type(SWITCHES[name]) is type(value):
        return FLAGS[name]
    return f"{FLAGS[name]} {_typed(value)}"


def user_message(exc: ZflockError) -> str:
    """The one line ``zflock`` prints for ``exc``: the API's message with its parameter,
    and any other it names, spelled as the flags that set them — ``log_every = 0: ...``
    becomes ``--log-every 0: ...``, ``rerun = 'spawn': ...`` ``--rerun spawn: ...``,
    ``pass overwrite=True`` ``pass --overwrite`` (zflock/errors.py: the convention).  Always
    one line: a message that holds several (another library's, quoted) is joined."""
    text = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    param, flag = exc.param, flag_of(exc.param)
    if flag is None:  # not about a parameter the command line sets (a scenario field, a path): as it is
        return text
    head = f"{param} = {exc.value!r}"
    if text.startswith(head):
        switch = param in SWITCHES and SWITCHES[param] == exc.value
        text = (flag if switch else f"{flag} {_typed(exc.value)}") + text[len(head):]
    elif text.startswith((f"{param}:", f"{param} ")):
        text = flag + text[len(param):]
    return _REFERENCE.sub(lambda m: _flag_for(m.group(1), m.group(2)), text)


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a shipped scenario name (see `zflock scenarios`) or a TOML file")
    p.add_argument("--duration", type=float, metavar="S", help="override scenario.duration_s")
    p.add_argument("--dt", type=float, metavar="S", help="override scenario.dt_s (the round period)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any scenario field, e.g. law.gamma=0.05 or followers.2.theta=[40.0]")


def _load(args):
    from zflock.api import load

    return load(args.scenario, duration_s=args.duration, dt_s=args.dt, overrides=args.overrides)


def build_parser() -> argparse.ArgumentParser:
    from zflock import __version__

    ap = argparse.ArgumentParser(prog="zflock",
                                 description="Distributed adaptive flocking of Lagrange networks over Zenoh.")
    ap.add_argument("--version", action="version", version=f"zflock {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run a scenario (distributed by default)")
    _scenario_args(p)
    p.add_argument("--inproc", action="store_true", help="run every role in this process (no Zenoh)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="run directory (default runs/<run id>); must be new or empty")
    p.add_argument("--overwrite", action="store_true",
                   help="let --out replace a directory that holds an earlier run (all of it is deleted first)")
    p.add_argument("--rerun", nargs="+", default=["save"], metavar="MODE",
                   help="save (default: monitor.rrd in the run directory), spawn, serve, off, or connect URL")
    p.add_argument("--focus", type=int, metavar="I",
                   help="the follower whose sensing sphere and α_ij the live view draws (default 1)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--log-every", type=int, default=1, metavar="M",
                   help="store every M-th round only (long runs; the summary's metrics then come from those rounds)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--no-disk-check", action="store_true",
                   help="start even if the planned store and recording would not fit on the disk (the run then stops "
                        "when the disk is full, keeping every round it stored)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="a JSON5 Zenoh config file, the base of every process's Zenoh configuration "
                        "(its settings win; zflock fills in only what it leaves unset, and the endpoints)")
    p.add_argument("--run-id", help="the run id (default: scenario name, time and a random suffix)")
    from zflock.net.cliargs import add_pace_arguments

    add_pace_arguments(p)
    p.add_argument("--outages", metavar="RUN|FILE",
                   help="with --inproc: replay the lost followers of a finished run (its directory or summary.json, "
                        "or a JSON list of {follower, from_round, to_round}); with that run's scenario.toml it gives "
                        "that run's numbers bit for bit")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sweep", help="run a grid of scenario fields (x seeds) on Dask into one table and a figure")
    _scenario_args(p)
    p.add_argument("--grid", action="append", required=True, metavar="FIELD=V1,V2,...",
                   help="a scenario field and its values, e.g. law.alpha=0.02,0.04 or 'init.theta_hat0=[0.0],[20.0]' "
                        "(repeat for the product of several)")
    p.add_argument("--seeds", type=int, default=1, metavar="K",
                   help="run each point that has random parts (a [network] loss, jitter or noise) with K seeds: "
                        "network.seed = s0 .. s0+K-1")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="worker processes of the local Dask cluster (default: the CPU count)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="the sweep's directory: results.parquet, the figure, sweep.json; re-running resumes it")
    p.add_argument("--scheduler", metavar="URL",
                   help="an existing Dask scheduler, e.g. tcp://HOST:8786, instead of a local cluster")
    p.add_argument("--mode", choices=("inproc", "distributed"), default="inproc",
                   help="run each point in-process (default) or as a distributed run")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="with --mode distributed: place each point's plant, leader and followers on the workers of "
                        "this Dask scheduler, as `zflock run --cluster` (tls://HOST:8786; tcp:// only with "
                        "--security off); the points' orchestrators run here, --workers at a time (docs/cluster.md)")
    p.add_argument("--place", action="append", default=[], metavar="ROLE=WORKER_OR_HOST",
                   help="with --cluster: where a point's process runs, as `zflock run --place` (repeatable)")
    from zflock.net.cliargs import add_security_argument

    add_security_argument(p)
    p.add_argument("--keep-runs", action="store_true",
                   help="keep each point's run directory (DIR/runs/<digest>/, with figures)")
    p.add_argument("--plot", default="final_velocity_error", metavar="FIELD",
                   help="the summary field drawn against the first grid field (default final_velocity_error)")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("scenarios", help="list the shipped scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("check", help="validate a scenario and print its graph at t = 0")
    _scenario_args(p)
    p.add_argument("--json", action="store_true", help="print the check as JSON")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 if the scenario breaks an assumption of the theorem for its law")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("view", help="replay a finished run into Rerun")
    p.add_argument("run_dir", type=Path,
                   help="a run directory written by `zflock run` (holds meta.json and store.zarr)")
    p.add_argument("--rerun", nargs="+", default=["save"], metavar="MODE",
                   help="save (default: replay.rrd in the run directory), spawn, serve or connect URL")
    p.add_argument("--focus", type=int, metavar="I",
                   help="the follower whose sensing sphere and α_ij the view draws (default 1)")
    p.set_defaults(func=cmd_view)

    try:
        from orchestrator.cli import roles as cli_roles
    except ImportError:  # pragma: no cover - the distributed runtime is part of the package
        cli_roles = None
    if cli_roles is not None:
        cli_roles.register(sub)
    return ap


def _rerun_mode(values: list[str]) -> tuple[str, str | None]:
    from zflock.api import rerun_mode

    return rerun_mode(values)


def cmd_run(args) -> int:
    """``zflock run``: ``zflock.load`` and ``zflock.run`` (zflock/api.py), printed."""
    from zflock import api
    from orchestrator.run.runner import default_run_dir, new_run_id

    from orchestrator.run.console import KeyReader, RunControl
    from zflock.net.cliargs import parse_pace

    pace = parse_pace(args.pace)  # a UsageError naming --pace and the text
    sc = _load(args)
    rerun_mode, _ = _rerun_mode(args.rerun)  # validate before starting anything
    options = {}
    if args.inproc and (getattr(args, "cluster", None) or getattr(args, "place", None)):
        raise UsageError("--cluster/--place: a run placed on a cluster is a distributed run; drop --inproc")
    if not args.inproc:
        from orchestrator.cli.roles import distributed_options_from_cli

        options = distributed_options_from_cli(args)  # a bad --zenoh-config fails before the run directory exists

    def started(run_dir: Path) -> None:
        args.run_dir = run_dir  # where main() writes the traceback of an internal error
        note = _duration_note(sc)
        if note:
            print(f"zflock: note: {note}", file=sys.stderr)
        _warn_assumptions(sc)
        from orchestrator.cli.roles import warn_if_python_kernels

        warn_if_python_kernels()

    run_id = args.run_id or new_run_id(sc)
    out = args.out if args.out is not None else default_run_dir(run_id)  # kept (zflock.run's own default is temporary)
    control = RunControl()
    try:
        with KeyReader(control.key) as keys:  # on a terminal: single keys pause, step, pace (console.py)
            control.active = keys.active
            result = api.run(sc, "inproc" if args.inproc else "distributed", out, overwrite=args.overwrite,
                             run_id=run_id, figures=not args.no_figures, rerun=args.rerun, progress=not args.quiet,
                             keep_monitor=rerun_mode == "serve", log_every=args.log_every, on_start=started,
                             outages=args.outages, pace=pace, start_paused=args.start_paused,
                             disk_check=not args.no_disk_check, focus=args.focus,
                             control=control if keys.active else None, **options)
    except api.RunInterrupted as exc:
        _print_summary(exc.result.summary, exc.result.run_dir)
        _print_store_errors(exc.result.summary)
        print(f"zflock: {exc}", file=sys.stderr)
        return exit_status(exc)  # the shell's convention: 130 for Ctrl-C (SIGINT), 143 for SIGTERM
    with result:
        _print_summary(result.summary, result.run_dir)
        _print_store_errors(result.summary)
        _print_recording(result.run_dir / "monitor.rrd")
        if result.monitor is not None and result.ok:
            print(f"the run is over; the web viewer stays up at {result.monitor.address} — Ctrl-C to stop it",
                  flush=True)
            result.monitor.serve_until_interrupted()
    if not result.ok:
        print(f"zflock: run failed: {result.error} "
              f"(logs up to round {result.summary['rounds']} are in {result.run_dir})", file=sys.stderr)
        return EXIT_RUN_FAILED
    return 0


def cmd_sweep(args) -> int:
    """``zflock sweep``: ``zflock.sweep`` (zflock/sweeps.py), printed."""
    from zflock.sweeps import sweep

    res = sweep(args.scenario, args.grid, out=args.out, seeds=args.seeds, workers=args.workers,
                duration_s=args.duration, dt_s=args.dt, overrides=args.overrides, scheduler=args.scheduler,
                mode=args.mode, keep_runs=args.keep_runs, plot=args.plot, progress=not args.quiet,
                cluster=args.cluster, place=args.place, security=args.security == "on",
                echo=(lambda text: None) if args.quiet else None)
    if res.rows and not args.quiet:
        _print_sweep_rows(res.rows, [_grid_field(g) for g in args.grid], args.plot)
    print(f"{len(res.rows)} points in {res.table_path} (ran {res.ran}, already there {res.skipped}, "
          f"failed {res.failed})" + (f"; figure {res.figure}" if res.figure else ""))
    if res.failed:
        print(f"zflock: {res.failed} point(s) failed: their rows say why (status, error); "
              "the same command runs them again", file=sys.stderr)
        return EXIT_RUN_FAILED
    return 0


def _print_store_errors(summary: dict) -> None:
    """A store that could not be read or a summary that could not be written: one line each."""
    for key in ("store_error", "summary_error"):
        if summary.get(key):
            print(f"zflock: {summary[key]}", file=sys.stderr)


SWEEP_ROWS_SHOWN = 40


def _grid_field(text: str) -> str:
    return text.split("=", 1)[0].strip()


def _print_sweep_rows(rows: list[dict], fields: list[str], plot: str) -> None:
    """The sweep's points: grid values (and seed), status, the plotted field."""
    seeds = any(r.get("network.seed") is not None for r in rows)
    cols = fields + (["network.seed"] if seeds and "network.seed" not in fields else [])
    t = _table(f"{len(rows)} points", *cols, "status", plot)

    def cell(v) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "–" if v is None else json.dumps(v) if isinstance(v, (list, dict)) else str(v)

    shown = rows if len(rows) <= SWEEP_ROWS_SHOWN else rows[:SWEEP_ROWS_SHOWN]
    for r in shown:
        t.add_row(*[cell(r.get(c)) for c in cols], r.get("status", "–"), cell(r.get(plot)))
    if len(rows) > len(shown):
        t.add_row(*(["…"] * (len(cols) + 2)))
    _print(t)


def _table(title: str, *columns: str, show_header: bool = True):
    """A rich table whose title, headers and cells are plain text: brackets in a value or a
    unit ("[s]", "[ms]", "[j, i]") are never read as rich markup (which swallows them)."""
    from rich.table import Table
    from rich.text import Text

    class PlainTable(Table):
        def add_row(self, *cells, **kw):
            super().add_row(*[Text(str(c)) for c in cells], **kw)

    t = PlainTable(title=Text(title), show_header=show_header)
    for c in columns:
        t.add_column(Text(c))
    return t


def _print(t) -> None:
    from rich.console import Console

    Console().print(t)


LIST_SHOWN = 8
"""Longest list printed whole in a table (edges at 200 followers run to ~900)."""


def _short_list(items: list, shown: int = LIST_SHOWN, where: str = "") -> str:
    """``[[0, 1], [1, 2]]`` whole when short; else a count, the first few, and where the rest is."""
    if len(items) <= shown:
        return str(items)
    head = ", ".join(str(x) for x in items[:shown])
    return f"{len(items)}: {head}, … and {len(items) - shown} more" + (f" ({where})" if where else "")


def _seconds(x: float) -> str:
    """A duration with the digits it needs: 600 s, 0.02 s, 1.5e-05 s."""
    return f"{x:.6g} s"


def _print_summary(summary: dict, run_dir: Path) -> None:
    t = _table(f"{summary['scenario']} ({summary['mode']})", show_header=False)
    rate = summary.get("rounds_per_s")
    timing = [f"start-up {summary['startup_s']:.2f} s" if summary.get("startup_s") is not None else None,
              f"rounds {summary['loop_s']:.2f} s" if summary.get("loop_s") is not None else None]
    rows = [
        ("status", summary["status"]),
        ("rounds", f"{summary['rounds']} × dt {_seconds(summary['dt'])} = {_seconds(summary['duration_s'])}"),
        ("wall time", f"{summary['wall_s']:.2f} s"
         + (f" ({', '.join(x for x in timing if x)})" if any(timing) else "")),
        ("rounds per second", f"{rate:.0f} (the rounds loop alone)" if rate else "–"),
    ]
    where = f"all in {run_dir / 'summary.json'}"
    if "final_velocity_error" in summary:
        rows += [
            ("final max ||q̇_i − q̇_0||", f"{summary['final_velocity_error']:.3e} m/s"),
            ("min pair distance", f"{summary['min_distance']:.2f} m"),
            ("edges at t = 0 [j, i]", _short_list(summary["edges_initial"], where=where)),
            ("edges added", _short_list(summary["edges_added"], where=where)),
            ("edges lost", _short_list(summary["edges_lost"], where=where)),
        ]
    for text in summary.get("assumptions", {}).get("warnings", []):
        rows.append(("warning", text))
    rows.append(("run directory", str(run_dir)))
    for k, v in rows:
        t.add_row(k, v)
    _print(t)


def cmd_scenarios(args) -> int:
    from rich.console import Console
    from rich.text import Text
    from zflock.core.scenario import load_scenario, scenario_names

    rows = []
    for name in scenario_names():
        sc = load_scenario(name)
        rows.append((name, sc.law.kind, sc.n_followers, sc.leader.kind, f"{sc.duration_s:g}", f"{sc.dt_s:g}",
                     sc.description))
    heads = ("name", "law", "followers", "leader", "duration [s]", "dt [s]")
    title = "shipped scenarios (zflock/scenarios/)"
    console = Console()
    compact = _table(title, *heads)
    for row in rows:
        compact.add_row(*row[:-1])
    for col in compact.columns:
        col.no_wrap = True  # a name is copied from here
    if console.width - console.measure(compact).maximum >= 40:  # room for the descriptions in a column
        t = _table(title, *heads, "description")
        for row in rows:
            t.add_row(*row)
        for col in t.columns[:-1]:
            col.no_wrap = True  # only the description wraps
        console.print(t)
        return 0
    console.print(compact)  # a narrow terminal: the descriptions below, each wrapped to its width
    for row in rows:
        console.print(Text(f"{row[0]}: {row[-1]}"))
    return 0


def _duration_note(sc) -> str | None:
    """When scenario.duration_s is not a whole number of rounds: what is run instead."""
    if abs(sc.rounds * sc.dt_s - sc.duration_s) <= 1e-9 * max(1.0, sc.duration_s):
        return None
    return (f"scenario.duration_s = {_seconds(sc.duration_s)} is {sc.duration_s / sc.dt_s:.4g} rounds of "
            f"dt = {_seconds(sc.dt_s)}: the run is {sc.rounds} rounds = {_seconds(sc.rounds * sc.dt_s)}")


def _warn_assumptions(sc) -> None:
    """One line on stderr per assumption of the theorems the scenario breaks."""
    from zflock.analysis.metrics import theorem_assumptions

    for text in theorem_assumptions(sc)["warnings"]:
        print(f"zflock: warning: {text}", file=sys.stderr)


def cmd_check(args) -> int:
    from zflock.analysis.metrics import graph_check

    sc = _load(args)
    chk = graph_check(sc)
    chk.update({"scenario": sc.name, "law": sc.law.kind, "followers": sc.n_followers, "rounds": sc.rounds,
                "digest": sc.digest})
    broken = chk["assumptions"]["warnings"]
    status = EXIT_RUN_FAILED if (broken and args.strict) else 0
    if args.json:
        print(json.dumps(chk, indent=2))
        return status
    verdict = ("valid" if not broken
               else f"valid, but {len(broken)} assumption(s) of {chk['assumptions']['theorem']} broken")
    t = _table(f"{sc.name}: {verdict} ({sc.n_followers} followers, law {sc.law.kind}, {sc.rounds} rounds)",
               show_header=False)
    t.add_row("edges of Ḡ(0) [j, i]", _short_list(chk["edges_initial"], where="all with --json"))
    t.add_row("λmin(H(0))", f"{chk['lambda_min_H0']:.4f}")
    t.add_row("leader reaches every follower", "yes" if chk["leader_reaches_all"] else
              f"NO — not follower(s) {', '.join(map(str, chk['followers_unreached']))}")
    t.add_row("min distance at t = 0", f"{chk['min_distance_m']:.2f} m "
              f"(collision distance {sc.collision_distance_m:g} m)")
    t.add_row("sup ||q̈_0||", f"{chk['leader_max_accel_m_s2']:.4e} m/s²")
    t.add_row("σ_l = √n · sup ||q̈_0||", f"{chk['sigma_l']:.4e} m/s²")
    if sc.law.kind == "B":
        t.add_row("Theorem 2 bound max{σ_l, σ_l/√λmin(H(0))}", f"{chk['theorem2_alpha_bound']:.4e}")
        ok = "satisfies" if chk["alpha_satisfies_theorem2"] else "does NOT satisfy"
        t.add_row("law B α", f"{sc.law.alpha} ({ok} the bound)")
    for text in broken:
        t.add_row("assumption broken", text)
    note = _duration_note(sc)
    if note:
        t.add_row("note", note)
    _print(t)
    if broken:
        print(f"zflock: {len(broken)} assumption(s) of {chk['assumptions']['theorem']} broken"
              + ("" if args.strict else " (with --strict the exit status would be 1)"), file=sys.stderr)
    return status


def cmd_view(args) -> int:
    from orchestrator.monitor.replay import replay_run

    from zflock.store import open_run

    mode, url = _rerun_mode(args.rerun)
    if mode == "off":
        raise UsageError("--rerun off: nothing to replay into (save, spawn, serve or connect URL)")
    run_dir = args.run_dir
    if not run_dir.is_dir():
        raise UsageError(f"{run_dir}: no such run directory")
    if not (run_dir / "meta.json").is_file():
        raise UsageError(f"{run_dir}: not a run directory (no meta.json)")
    reader = open_run(run_dir)  # a store that cannot be read: its StoreError, one line
    if reader.rounds == 0 and reader.final is None:
        raise UsageError(f"{run_dir}: the store holds no rounds: nothing to replay")
    n = int(reader.meta.get("n_followers", 0))
    if args.focus is not None and not 1 <= args.focus <= n:
        raise UsageError(f"--focus {args.focus}: the run has followers 1..{n}")
    print(f"{run_dir}: {reader.describe()}")
    out = replay_run(run_dir, mode=mode, url=url, focus=args.focus)
    if out:
        _print_recording(out)
    return 0


def _print_recording(path: Path) -> None:
    """Where the live view's recording is, and how to look at it (docs/monitor.md)."""
    if path.is_file():
        print(f"live view recording: {path} — open it with `rerun {path}` (docs/monitor.md: what each view shows)")


USER_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT, errno.ENOTDIR,
               errno.EISDIR, errno.EEXIST, errno.EMFILE, errno.ENFILE}
"""OSErrors that are the machine's state (a full disk, a read-only or vanished directory),
not a bug: one line, status 2."""


def _write_traceback(run_dir: Path | None) -> str:
    """Write the current exception's traceback to the run directory's logs/traceback.txt,
    or to a temporary file; returns where (or why it could not)."""
    import tempfile
    import traceback

    text = f"zflock {' '.join(sys.argv[1:])}\n\n" + traceback.format_exc()
    if run_dir is not None:
        try:
            path = Path(run_dir) / "logs" / "traceback.txt"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            return str(path)
        except OSError:
            pass
    try:
        fd, name = tempfile.mkstemp(prefix="zflock-traceback-", suffix=".txt")
        with open(fd, "w") as f:
            f.write(text)
        return name
    except OSError as exc:
        return f"nowhere ({exc.strerror})"


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ZflockError as exc:  # every error zflock raises on purpose: one line, its exit status
        print(f"zflock: {user_message(exc)}", file=sys.stderr)
        return exit_status(exc)
    except ModuleNotFoundError as exc:
        print(f"zflock: missing dependency '{exc.name}': install the package with `pip install -e .`", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        print("zflock: interrupted", file=sys.stderr)
        return exit_status(exc)
    except OSError as exc:
        if exc.errno in USER_ERRNOS:
            where = f": {exc.filename}" if exc.filename else ""
            print(f"zflock: {exc.strerror or exc}{where}", file=sys.stderr)
            return EXIT_USAGE
        return _internal_error(exc, args)
    except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback in a file
        return _internal_error(exc, args)


def _internal_error(exc: BaseException, args) -> int:
    path = _write_traceback(getattr(args, "run_dir", None))
    text = " ".join(str(exc).split())[:300]
    print(f"zflock: internal error (a bug): {type(exc).__name__}: {text} (traceback in {path})", file=sys.stderr)
    return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
