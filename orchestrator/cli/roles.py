"""The distributed runtime's part of the ``zflock`` command line.

``register(subparsers)`` adds

    zflock plant  --run ID --scenario FILE [--listen EP] [--connect EP] [--zenoh-config FILE] [--tls-dir DIR]
    zflock leader --run ID --scenario FILE --connect EP --tls-dir DIR ...
    zflock agent  --run ID --scenario FILE --id I --connect EP --tls-dir DIR ...
    zflock compare RUN_A RUN_B [--tol X]
    zflock bench [--followers 4 16 64 256] [--rounds N] [--repeat K] [--security on|off|both] [--json FILE]

and the distributed flags of ``zflock run`` (``--listen``, ``--plant-listen``, ``--connect``,
``--external``, ``--zenoh-plain``, ``--security``, ``--tls-san``, ``--tls-bundles``);
``distributed_options_from_cli`` turns them into the options ``zflock.run`` passes to the
distributed run when it is not ``--inproc``.

One run over several machines (every process needs the same scenario file and run id, and
each process started by hand the certificate bundle the run writes for it):

    host A$ zflock run SC --run-id r1 --listen tls/0.0.0.0:7450 --plant-listen tls/0.0.0.0:7451 \\
                --external agent-3,agent-4 --tls-san HOST_A --tls-bundles bundles/
    host B$ zflock agent --run r1 --scenario scenario.toml --id 3 --tls-dir bundles/agent-3 \\
                --connect tls/HOST_A:7451 --connect tls/HOST_A:7450
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _add_run_flags(run_parser: argparse.ArgumentParser) -> None:
    """The ``run`` subcommand's flags for the distributed mode (``--zenoh-config`` is
    defined with ``run`` itself, orchestrator/cli/, as the in-process run reads it too)."""
    from zflock.net.cliargs import add_security_argument

    group = run_parser.add_argument_group("distributed run")
    add = group.add_argument

    add("--listen", action="append", default=[], metavar="ENDPOINT",
        help="the orchestrator's endpoint (default: a free port on 127.0.0.1)")
    add("--plant-listen", action="append", default=[], metavar="ENDPOINT",
        help="the plant's endpoint (default: a free port on 127.0.0.1)")
    add("--connect", action="append", default=[], metavar="ENDPOINT",
        help="connect the orchestrator to this endpoint too (e.g. an external plant's)")
    add("--external", default="", metavar="NAMES",
        help="processes started by hand elsewhere, e.g. agent-3,agent-4 (the run waits for them; "
             "each gets a certificate bundle to copy to its host; 'monitor': a read-only subscriber's bundle)")
    add_security_argument(group)
    add("--tls-san", action="append", default=[], metavar="ADDR",
        help="an address (IP or DNS name) the listeners are dialled on from other hosts, written into the "
             "certificates (repeatable; loopback, explicit listen hosts and, for a 0.0.0.0 listener, this "
             "host's interface addresses are always in)")
    add("--tls-bundles", type=Path, default=None, metavar="DIR",
        help="write the --external processes' certificate bundles into DIR/<name>/ (default: the run's "
             "private key directory, printed); removed when the run ends")
    add("--cluster", default=None, metavar="ADDRESS",
        help="place the plant, the leader and the followers on the workers of this Dask scheduler "
             "(tls://HOST:8786; its TLS files from Dask's own configuration; tcp:// only with --security off); "
             "the orchestrator stays here (docs/cluster.md)")
    add("--place", action="append", default=[], metavar="ROLE=WORKER_OR_HOST",
        help="with --cluster: where a process runs, e.g. plant=10.0.0.2 or agent-1..8=HOST (a host, a worker's "
             "address or name; repeatable; default round-robin over the workers)")
    add("--zenoh-plain", action="store_true",
        help="do not apply zflock's Zenoh latency tuning (lowlatency, QoS off, handover runtime)")
    add("--no-forkserver", dest="forkserver", action="store_false",
        help="start every process with a fresh interpreter instead of forking a preloaded one "
             "(orchestrator/run/forkserver.py; slower start-up, the same run)")


def zenoh_options_from_run_args(args):
    """The Zenoh options of ``zflock run``'s flags; a bad ``--zenoh-config`` raises its
    TransportError (a RunError), which ``zflock`` prints as one line."""
    from zflock.net.transport import options_from_args

    return options_from_args(args)


def distributed_options_from_cli(args) -> dict:
    """The options of the distributed run that ``zflock run``'s flags give: the keyword
    arguments ``zflock.run(sc, "distributed", ...)`` passes on to
    ``orchestrator.run.distributed.run_distributed``.  A bad ``--zenoh-config`` fails here,
    before the run directory exists."""
    external = [x.strip() for x in (getattr(args, "external", "") or "").split(",") if x.strip()]
    placed = {}
    if getattr(args, "cluster", None) is not None:
        placed["cluster"] = args.cluster
    if getattr(args, "place", None):
        placed["place"] = list(args.place)
    return dict(**placed,opts=zenoh_options_from_run_args(args), plant_listen=getattr(args, "plant_listen", None) or (),
                external=external, forkserver=getattr(args, "forkserver", True),
                security=getattr(args, "security", "on") == "on", tls_sans=getattr(args, "tls_san", None) or (),
                bundles=getattr(args, "tls_bundles", None))


# ----------------------------------------------------------------------------- roles


def _role(module: str):
    def run(args) -> int:
        import importlib

        from zflock.net.roleproc import role_run

        mod = importlib.import_module(f"{module}.process")
        return role_run(mod._run, args, f"zflock {module}")

    return run


def cmd_compare(args) -> int:
    from zflock.analysis.compare import compare_runs, print_comparison

    cmp = compare_runs(args.run_a, args.run_b)  # a run that cannot be read: its StoreError, one line
    print_comparison(cmp, args.tol, str(args.run_a), str(args.run_b))
    return 1 if cmp.differs(args.tol) else 0


def warn_if_python_kernels() -> None:
    """One warning on stderr when the per-round kernels are not the compiled ones
    (orchestrator/run/health.py ``kernels_in_use``): which run and why, and how to build them —
    a run or a bench on the Python forms is several times slower, and said nothing."""
    from orchestrator.run.health import kernels_in_use

    in_use = kernels_in_use()
    if in_use == "compiled":
        return
    from zflock.core import kernels
    from zflock.net import codec

    what = "per-round kernels are" if in_use == "python" else "wire codec is"
    status = kernels.STATUS if in_use == "python" else codec.STATUS
    why = status.removeprefix("Python forms").lstrip(": ").split("; ")[0].strip()
    if why.startswith("(") and why.endswith(")"):
        why = why[1:-1]
    cure = ("unset ZFLOCK_KERNELS to run the compiled ones" if why == "ZFLOCK_KERNELS=python" else
            "build the compiled ones with `python setup.py build_ext --inplace` in a clone, or `pip install -e .`")
    print(f"zflock: warning: the {what} the Python forms, several times slower than the compiled "
          f"ones ({why}); {cure}", file=sys.stderr, flush=True)


def _bench(args) -> int:
    from orchestrator.bench import main_from_args

    warn_if_python_kernels()
    return main_from_args(args)


def register(sub) -> None:
    """Add the distributed runtime's subcommands to ``zflock``'s subparsers.  Nothing
    here imports Zenoh or the step functions: those load when a command runs."""
    from orchestrator.bench import add_bench_arguments
    from zflock.net.cliargs import add_rejoin_argument, add_role_arguments

    if "run" in sub.choices:
        _add_run_flags(sub.choices["run"])
    for role, text in (("plant", "start the plant of a run by hand (the hub: it listens)"),
                       ("leader", "start the leader of a run by hand"),
                       ("agent", "start follower --id I of a run by hand")):
        p = sub.add_parser(role, help=text)
        add_role_arguments(p, role)
        if role == "agent":
            add_rejoin_argument(p)
        p.set_defaults(func=_role(role))

    p = sub.add_parser("compare", help="largest difference per quantity between two runs' logs")
    p.add_argument("run_a", type=Path, metavar="RUN_A", help="a run directory written by `zflock run`")
    p.add_argument("run_b", type=Path, metavar="RUN_B", help="the run directory to compare it with")
    p.add_argument("--tol", type=float, default=0.0, help="allowed absolute difference (default 0: bit for bit)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("bench", help="rounds per second: distributed, in-process and the bare Zenoh floor")
    add_bench_arguments(p)
    p.set_defaults(func=_bench)


if __name__ == "__main__":  # pragma: no cover
    from orchestrator.cli import main

    sys.exit(main())
