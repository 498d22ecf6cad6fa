"""Who takes part in a distributed run and how they link.

Topology (peers in Zenoh's default peer_to_peer routing do not forward between other
peers, so whoever must talk is linked directly)::

            ┌──────────── orchestrator (listens O) ────────────┐
            │ telemetry, events, liveliness        events, liveliness
          plant (listens P, connects O) ── meas/ctrl, leader/req/state ── agent-i, leader
                                                          (connect P and O)

``names`` are the processes the run waits for (plant, leader, agent-1..n); ``external``
those started by hand elsewhere, each given a certificate bundle (``--external``; a
``monitor`` only reads, so it is not waited for); the scheme is ``tls`` with the run's own
CA (zflock/net/security.py) or ``tcp`` with ``--security off``.  No process is started here.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

from zflock.errors import RunError
from zflock.net.keys import run_processes
from zflock.net.security import MONITOR, Identity, RunCredentials, SecurityError, listener_sans
from zflock.net.transport import (
    ACCEPT_MARGIN, TransportError, ZenohOptions, free_port, loopback, name_order, open_session,
)


class DistributedError(RunError):
    """The distributed run could not be set up (its endpoints, certificates or run
    directory): one line, for the command line."""


def endpoint_for_children(endpoint: str) -> str:
    """Children on this host reach a wildcard listener through loopback."""
    for wild, local in (("0.0.0.0", "127.0.0.1"), ("[::]", "[::1]")):
        if f"/{wild}:" in endpoint:
            return endpoint.replace(f"/{wild}:", f"/{local}:")
    return endpoint


class RunNetwork:
    """The run's endpoints and credentials: ``issue_credentials`` (a secured run),
    ``open_session`` (the orchestrator's, on a free loopback port unless ``opts.listen``
    names one), ``children(...)`` every launched process's endpoints."""

    def __init__(self, sc, run_id: str, run_dir: Path, opts: ZenohOptions | None, *, plant_listen: Iterable[str] = (),
                 external: Iterable[str] = (), also_connect: Iterable[str] = (), security: bool = True,
                 tls_sans: Iterable[str] = (), bundles: Path | None = None, placed: Iterable[str] = ()):
        self.sc, self.run_id, self.run_dir = sc, run_id, Path(run_dir)
        self.placed = set(placed)  # external processes this run starts on a cluster (cluster.py): their bundles travel
        # through the cluster, not by hand
        self.opts = opts or ZenohOptions()
        if self.opts.accept_pending is None:  # every process of the run dials this one (transport.ACCEPT_MARGIN)
            self.opts = dataclasses.replace(self.opts, accept_pending=sc.n_followers + ACCEPT_MARGIN)
        self.plant_listen = tuple(plant_listen)
        self.also_connect = tuple(also_connect)  # more endpoints every launched child connects to (taps, tests)
        self.names = run_processes(sc.n_followers)
        self.external = set(external)
        unknown = self.external - set(self.names) - {MONITOR}
        if unknown:
            raise DistributedError(f"--external {', '.join(sorted(unknown))}: not a process of this run "
                               f"(plant, leader, agent-1..agent-{sc.n_followers}, or monitor)")
        self.bundle_names = sorted(self.external, key=name_order)  # each gets a certificate bundle
        self.external.discard(MONITOR)
        self.security = bool(security)
        self.scheme = "tls" if self.security else "tcp"
        self.tls_sans = tuple(tls_sans)
        self.bundles = Path(bundles) if bundles is not None else None
        self.credentials: RunCredentials | None = None
        self.credentials_s: float | None = None
        self.my_listen: list[str] = []
        if not self.security and (self.tls_sans or self.bundles is not None):
            raise DistributedError("--tls-san and --tls-bundles are for certificates: "
                                   "with --security off there are none")
        for what, eps in (("--listen", self.opts.listen), ("--plant-listen", self.plant_listen),
                          ("--connect", self.opts.connect)):
            for ep in eps:
                if not ep.startswith(self.scheme + "/"):
                    raise DistributedError(
                        f"{what} {ep}: with --security {'on' if self.security else 'off'} the endpoints are "
                        f"{self.scheme}/HOST:PORT" + (" (or run with --security off)" if self.security else ""))

    @property
    def local(self) -> list[str]:
        """The processes this host starts."""
        return [n for n in self.names if n not in self.external]

    def issue_credentials(self, log_line: Callable[[str, str, str], None]) -> RunCredentials:
        """The run's CA and a certificate for every process: certificates into the run
        directory, keys into a private directory, a bundle for each external process; the
        orchestrator's own session uses its certificate."""
        names = self.local + ["orchestrator"]
        sans = listener_sans(list(self.opts.listen) + list(self.plant_listen), self.tls_sans)
        t0 = time.perf_counter()
        try:
            self.credentials = RunCredentials(self.run_id, names, cert_dir=self.run_dir / "certs",
                                              external=self.bundle_names, sans=sans, bundles=self.bundles)
        except SecurityError as exc:
            raise DistributedError(str(exc)) from None
        self.credentials_s = time.perf_counter() - t0
        self.opts = dataclasses.replace(self.opts, tls_dir=self.credentials.key_dir,
                                        identity=Identity("orchestrator", self.run_id, self.sc.n_followers))
        log_line("orchestrator", "info", f"{len(names) + len(self.bundle_names)} certificates of the run's own CA in "
                 f"{self.credentials_s * 1000:.0f} ms (certs/; names for the listeners: {', '.join(sans)})")
        for name, where in self.credentials.bundle_dirs.items():
            if name in self.placed:
                continue
            text = (f"certificate bundle for {name}: {where} — copy it to the host that runs {name} and give "
                    f"it as --tls-dir (it is removed when the run ends)")
            log_line("orchestrator", "info", text)
            print(f"zflock: {text}", file=sys.stderr, flush=True)
        return self.credentials

    def open_session(self):
        if self.opts.listen:
            self.my_listen = list(self.opts.listen)
            return open_session(self.opts)
        for attempt in range(3):  # a free port can be taken between the probe and the bind
            self.my_listen = [loopback(free_port(), self.scheme)]
            try:
                return open_session(self.opts.with_endpoints(listen=self.my_listen))
            except TransportError as exc:
                if "address already in use" not in str(exc) or attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def children(self) -> tuple[ZenohOptions, ZenohOptions, list[str], list[str]]:
        """(the plant's options, every other launched process's, the plant's endpoints as
        the others dial them, the orchestrator's): the plant listens (a free loopback port
        unless ``--plant-listen``) and connects to the orchestrator; the others connect to
        both (and to ``also_connect``)."""
        my_eps = [endpoint_for_children(e) for e in self.my_listen]
        if "plant" not in self.external:
            plant_listen = list(self.plant_listen) or [loopback(free_port(), self.scheme)]
            plant_eps = [endpoint_for_children(e) for e in plant_listen]
        elif "plant" in self.placed:  # started on a cluster's worker, listening on its address
            plant_listen, plant_eps = list(self.plant_listen), list(self.plant_listen)
        else:
            plant_listen, plant_eps = [], list(self.opts.connect)
        base = ZenohOptions(config_file=self.opts.config_file, tuned=self.opts.tuned,
                            connect_timeout_ms=self.opts.connect_timeout_ms, tls_dir=self.opts.tls_dir)
        taps = list(self.also_connect)
        return (base.with_endpoints(listen=plant_listen, connect=my_eps + taps),
                base.with_endpoints(connect=plant_eps + my_eps + taps), plant_eps, my_eps)

    def report(self) -> dict:
        """What logs/distributed.json says of the run's links."""
        return {"external": sorted(self.external - self.placed), "placed": sorted(self.placed, key=name_order),
                "security": {"mode": "on" if self.security else "off", "credentials_s": self.credentials_s,
                             "certificates": "certs/" if self.security else None,
                             "bundles": {n: str(p) for n, p in self.credentials.bundle_dirs.items()}
                             if self.credentials is not None else {}}}
