"""Who may join a run and what each process may send or read: a per-run certificate
authority, one certificate per process, and a generated Zenoh access-control config.

Identity (mutual TLS): every secured run creates its own CA (EC P-256, in memory only, so
no certificate can be added once the run has started) and signs one certificate per
process, common name = the process name (``plant``, ``leader``, ``agent-<i>``,
``orchestrator``, ``monitor``), with the SubjectAltNames its listeners are dialled on.
Zenoh's ``tls/`` transport runs with ``enable_mtls``: a peer without a certificate of the
run's CA gets no link.  ``RunCredentials`` writes the certificates with the run, the keys
in a fresh 0700 directory outside it (0600, ``O_EXCL``), and one bundle per
``--external`` process; keys and bundles are removed when the run ends.

Least privilege (``access_control``): each process builds its own Zenoh config from its
identity — default deny, subjects matched by the peer's certificate common name, exactly
the flows of docs/design.md (``flows``, ``flows_seen_by``), enforced at both ends of a
link — so a peer with another role's valid certificate is refused.  docs/security.md says
what this covers and what it does not, and the files and flags.
"""
from __future__ import annotations

import datetime
import ipaddress
import os
import shutil
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from zflock.net.keys import RunKeys, parse_process_name, process_name
from zflock.errors import RunError

CA_FILE = "ca.pem"
MONITOR = "monitor"
"""A read-only subscriber of telemetry and events (a viewer on another host): it
publishes nothing and declares no liveliness token."""
LOOPBACK_SANS = ("127.0.0.1", "::1", "localhost")
VALIDITY_DAYS = 366
"""Certificates outlive any run (the CA dies with the run, so a longer life grants nothing)."""


class SecurityError(RunError):
    """Credentials that cannot be made or read; the text is one clear line."""


def cert_file(name: str) -> str:
    return f"{name}.pem"


def key_file(name: str) -> str:
    return f"{name}.key"


def check_name(name: str) -> str:
    """A process name of a run (``plant``, ``agent-3``, ...) or ``monitor``."""
    if name != MONITOR:
        process_name(*parse_process_name(name))
    return name


@dataclass(frozen=True)
class Identity:
    """Who this process is: which files of its ``--tls-dir`` it reads, and the subject
    its access-control config is written for."""

    name: str
    run_id: str
    n_followers: int

    def __post_init__(self) -> None:
        check_name(self.name)


# ----------------------------------------------------------------------------- certificates


def _crypto():
    """The ``cryptography`` pieces (imported on first use: role processes that only read
    files never load it)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _san_entries(sans: Iterable[str]):
    x509 = _crypto()[0]
    out, seen = [], set()
    for s in sans:
        s = s.strip().strip("[]")
        if not s or s in seen:
            continue
        seen.add(s)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(s)))
        except ValueError:
            out.append(x509.DNSName(s))
    return out


class _Authority:
    """The run's CA, in memory only."""

    def __init__(self, run_id: str):
        x509, hashes, _, ec, _, NameOID = _crypto()
        self.key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        self.not_before = now - datetime.timedelta(minutes=5)  # clocks of other hosts may lag a little
        self.not_after = now + datetime.timedelta(days=VALIDITY_DAYS)
        name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zflock"),
                          x509.NameAttribute(NameOID.COMMON_NAME, f"zflock run {run_id} CA"[:64])])
        ski = x509.SubjectKeyIdentifier.from_public_key(self.key.public_key())
        self.cert = (
            x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(self.not_before)
            .not_valid_after(self.not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(self.key, hashes.SHA256())
        )
        self._aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski)

    def issue(self, name: str, sans: Iterable[str]):
        """(certificate, private key) of process ``name``."""
        x509, hashes, _, ec, EKU, NameOID = _crypto()
        key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zflock"),
                             x509.NameAttribute(NameOID.COMMON_NAME, name)])
        cert = (
            x509.CertificateBuilder().subject_name(subject).issuer_name(self.cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(self.not_before).not_valid_after(self.not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(_san_entries(sans)), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(self._aki, critical=False)
            .sign(self.key, hashes.SHA256())
        )
        return cert, key


def _pem(cert) -> bytes:
    return cert.public_bytes(_crypto()[2].Encoding.PEM)


def _key_pem(key) -> bytes:
    ser = _crypto()[2]
    return key.private_bytes(ser.Encoding.PEM, ser.PrivateFormat.PKCS8, ser.NoEncryption())


def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Create ``path`` (never through a symlink, never over an existing file) with ``mode``."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), mode)
    try:
        os.fchmod(fd, mode)  # whatever the umask
        os.write(fd, data)
    finally:
        os.close(fd)


def _private_base() -> Path:
    """``$XDG_RUNTIME_DIR`` when it is ours and private (a per-user tmpfs), else the
    system temp dir (mkdtemp makes the directory 0700 either way)."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        try:
            st = os.stat(xdg)
            if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077:
                return Path(xdg)
        except OSError:
            pass
    return Path(tempfile.gettempdir())


def _private_dir(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=False, exist_ok=False)
    os.chmod(path, 0o700)
    return path


def local_addresses() -> list[str]:
    """Every address of this host's interfaces (for the certificate of a wildcard listener)."""
    import socket

    import psutil

    out = []
    for addrs in psutil.net_if_addrs().values():
        for a in addrs:
            if a.family in (socket.AF_INET, socket.AF_INET6):
                out.append(a.address.split("%")[0])
    return out


def endpoint_host(endpoint: str) -> str | None:
    """``tls/10.0.0.5:7447`` → ``10.0.0.5``; ``tls/[::1]:7447`` → ``::1``."""
    try:
        _, rest = endpoint.split("/", 1)
    except ValueError:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return rest[1:rest.index("]")] if "]" in rest else None
    return rest.rsplit(":", 1)[0] if ":" in rest else rest


def listener_sans(listen: Iterable[str], extra: Iterable[str] = ()) -> list[str]:
    """SubjectAltNames for the certificates: loopback, ``extra`` (``--tls-san``), the
    host of every explicit listen endpoint, and every local address when one of them is a
    wildcard (0.0.0.0 or [::])."""
    sans = list(LOOPBACK_SANS) + [s for s in extra]
    for ep in listen:
        host = endpoint_host(ep)
        if host in ("0.0.0.0", "::"):
            sans += local_addresses()
        elif host:
            sans.append(host)
    return list(dict.fromkeys(sans))


class RunCredentials:
    """A run's CA and certificates (see the module docstring for the layout).

    ``names`` are the processes started here (their files go to ``key_dir``),
    ``external`` those started elsewhere (a bundle each, under ``bundles``)."""

    def __init__(self, run_id: str, names: Iterable[str], *, cert_dir: Path, external: Iterable[str] = (),
                 sans: Iterable[str] = LOOPBACK_SANS, bundles: Path | None = None):
        names, external = [check_name(n) for n in names], [check_name(n) for n in external]
        self.sans = list(sans)
        self.cert_dir = Path(cert_dir)
        self.key_dir = None
        self.bundle_dirs: dict[str, Path] = {}
        self._made: list[Path] = []
        try:
            self.key_dir = Path(tempfile.mkdtemp(prefix=f"zflock-{run_id[:40]}-", dir=_private_base()))
            os.chmod(self.key_dir, 0o700)
            self._made.append(self.key_dir)
            ca = _Authority(run_id)
            ca_pem = _pem(ca.cert)
            self.cert_dir.mkdir(parents=True, exist_ok=True)
            (self.cert_dir / CA_FILE).write_bytes(ca_pem)
            _write_new(self.key_dir / CA_FILE, ca_pem, 0o644)
            base = Path(bundles) if bundles is not None else self.key_dir / "external"
            if external:
                base.mkdir(mode=0o700, parents=True, exist_ok=True)
            for name in names + external:
                cert, key = ca.issue(name, self.sans)
                pem = _pem(cert)
                (self.cert_dir / cert_file(name)).write_bytes(pem)
                if name in external:
                    where = base / name
                    if where.exists():
                        raise SecurityError(f"{where} exists already: bundles are never overwritten")
                    _private_dir(where)
                    self._made.append(where)
                    self.bundle_dirs[name] = where
                    _write_new(where / CA_FILE, ca_pem, 0o644)
                else:
                    where = self.key_dir
                _write_new(where / cert_file(name), pem, 0o644)
                _write_new(where / key_file(name), _key_pem(key), 0o600)
        except OSError as exc:
            self.close()
            raise SecurityError(f"cannot write the run's certificates: {exc}") from None
        except BaseException:
            self.close()
            raise

    @property
    def private_paths(self) -> list[Path]:
        """What ``close`` removes: the key directory and the bundles."""
        return list(self._made)

    def close(self) -> None:
        """Remove every private key this run wrote (the key directory and the bundles)."""
        for path in reversed(self._made):
            shutil.rmtree(path, ignore_errors=True)
        self._made = []


# ----------------------------------------------------------------------------- reading a bundle


@dataclass(frozen=True)
class TlsFiles:
    ca: Path
    cert: Path
    key: Path


def tls_files(tls_dir: Path, name: str) -> TlsFiles:
    """The CA certificate, ``name``'s certificate and key in ``tls_dir``; the key must
    not be readable by others."""
    d = Path(tls_dir)
    files = TlsFiles(d / CA_FILE, d / cert_file(name), d / key_file(name))
    for f in (files.ca, files.cert, files.key):
        if not f.is_file():
            raise SecurityError(f"--tls-dir {d}: no {f.name} (the bundle of '{name}' holds "
                                f"{CA_FILE}, {cert_file(name)} and {key_file(name)})")
    mode = files.key.stat().st_mode
    if mode & 0o077:
        raise SecurityError(f"{files.key}: the private key is readable by others (mode {stat.S_IMODE(mode):o}); "
                            f"chmod 600 it")
    return files


def tls_config(files: TlsFiles) -> dict:
    """``transport.link.tls`` for a process that both listens and dials with one
    certificate, and demands a certificate of the run's CA from every peer."""
    return {
        "root_ca_certificate": str(files.ca),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


# ----------------------------------------------------------------------------- access control


@dataclass(frozen=True)
class Flow:
    """``sender`` publishes on ``key`` (a put, or a liveliness token when ``token``) and
    every process in ``receivers`` takes it."""

    sender: str
    key: str
    receivers: tuple[str, ...]
    token: bool = False


def _agents(n: int) -> list[str]:
    return [f"agent-{i}" for i in range(1, n + 1)]


def flows(keys: RunKeys, n: int) -> list[Flow]:
    """Every flow of a run with ``n`` followers (docs/design.md, "Wire and keys")."""
    agents = _agents(n)
    readers = ("orchestrator", MONITOR)  # of telemetry and events
    out = [Flow("plant", keys.meas(i), (f"agent-{i}",)) for i in range(1, n + 1)]
    out += [Flow(f"agent-{i}", keys.ctrl(i), ("plant",)) for i in range(1, n + 1)]
    out += [Flow("plant", keys.leader_req, ("leader",)), Flow("leader", keys.leader_state, ("plant",)),
            Flow("plant", keys.telemetry, readers),
            Flow("orchestrator", keys.event("orchestrator"), ("plant", MONITOR)),
            # pause, resume, step, pace: the run's own orchestrator only
            Flow("orchestrator", keys.control, ("plant",))]
    out += [Flow(name, keys.event(name), readers) for name in ["plant", "leader"] + agents]
    # liveliness: the plant watches everyone it waits for; the others watch the plant
    out.append(Flow("plant", keys.alive("plant"), ("leader", *agents, "orchestrator", MONITOR), token=True))
    out += [Flow(name, keys.alive_of(name), ("plant", "orchestrator", MONITOR), token=True)
            for name in ["leader"] + agents]
    out.append(Flow("orchestrator", keys.alive("orchestrator"), ("plant", MONITOR), token=True))
    return out


def flows_seen_by(keys: RunKeys, n: int, name: str) -> list[Flow]:
    """The flows of ``flows(keys, n)`` that process ``name`` takes part in, as it sees
    them: those it sends, with all their receivers, and those it receives, with itself as
    the only receiver (who else receives them is no business of its access control).
    O(1) for a follower or the leader, O(n) for the plant, the orchestrator and the monitor."""
    if name in ("plant", "orchestrator", MONITOR):
        return [f if f.sender == name else Flow(f.sender, f.key, (name,), f.token)
                for f in flows(keys, n) if f.sender == name or name in f.receivers]
    role, i = parse_process_name(name)
    if role == "agent":
        if not 1 <= i <= n:
            return []  # not a process of this run
        out = [Flow("plant", keys.meas(i), (name,)), Flow(name, keys.ctrl(i), ("plant",))]
    else:  # the leader
        out = [Flow("plant", keys.leader_req, (name,)), Flow(name, keys.leader_state, ("plant",))]
    return out + [Flow(name, keys.event(name), ("orchestrator", MONITOR)),
                  Flow("plant", keys.alive("plant"), (name,), token=True),
                  Flow(name, keys.alive_of(name), ("plant", "orchestrator", MONITOR), token=True)]


def subscriptions(keys: RunKeys, name: str) -> tuple[list[str], list[str]]:
    """(data subscriptions, liveliness subscriptions) that process ``name`` declares."""
    role, ident = ("monitor", 0) if name == MONITOR else parse_process_name(name)
    data = {"plant": [keys.everything], "agent": [keys.meas(ident)], "leader": [keys.leader_req],
            "orchestrator": [keys.telemetry, keys.event_all], "monitor": [keys.telemetry, keys.event_all]}[role]
    return data, [keys.alive_all]


def _includes(expr: str, key: str) -> bool:
    import zenoh

    return zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key))


Permissions = dict[tuple[str, str, str], set[str]]
"""(subject, flow, message) → the key expressions allowed."""


def permissions(me: Identity) -> Permissions:
    """What may cross a link between process ``me`` and each other process, in each
    direction (the module docstring): from the flows ``me`` takes part in only."""
    keys = RunKeys(me.run_id)
    allowed: Permissions = {}
    subs: dict[str, tuple[list[str], list[str]]] = {}
    included: dict[tuple[str, str], bool] = {}

    def subs_of(name: str):
        if name not in subs:
            subs[name] = subscriptions(keys, name)
        return subs[name]

    def including(exprs: list[str], key: str) -> list[str]:
        out = []
        for e in exprs:
            hit = included.get((e, key))
            if hit is None:
                hit = included[e, key] = _includes(e, key)
            if hit:
                out.append(e)
        return out

    def allow(subject: str, flow: str, message: str, exprs: Iterable[str]) -> None:
        allowed.setdefault((subject, flow, message), set()).update(exprs)

    for f in flows_seen_by(keys, me.n_followers, me.name):
        put, declare = (("liveliness_token", "declare_liveliness_subscriber") if f.token
                        else ("put", "declare_subscriber"))
        pick = 1 if f.token else 0
        if f.sender == me.name:
            for r in f.receivers:
                allow(r, "egress", put, [f.key])
                allow(r, "ingress", declare, including(subs_of(r)[pick], f.key))
        else:
            allow(f.sender, "ingress", put, [f.key])
            allow(f.sender, "egress", declare, including(subs_of(me.name)[pick], f.key))
    return allowed


def access_control(me: Identity) -> dict:
    """The ``access_control`` config of process ``me``: exactly ``permissions(me)``,
    written compactly.  Zenoh grants a policy's every subject every (flow, message, key)
    of each of its rules, so a rule is one (flow, message) and the keys allowed with it,
    and a policy joins the rules that the same set of subjects hold: the keys a flow gives
    every peer alike (the plant's subscription, its liveliness token, ...) are written
    once for all of them instead of once per peer, and no subject gains anything."""
    holders: dict[tuple[str, str, tuple[str, ...]], list[str]] = {}
    for (subject, flow, message), exprs in permissions(me).items():
        if exprs:  # (an empty set allows nothing)
            holders.setdefault((flow, message, tuple(sorted(exprs))), []).append(subject)
    by_subjects: dict[tuple[str, ...], list[dict]] = {}
    for (flow, message, exprs), subjects in sorted(holders.items()):
        by_subjects.setdefault(tuple(sorted(subjects)), []).append(
            {"messages": [message], "flows": [flow], "permission": "allow", "key_exprs": list(exprs)})
    rules, policies = [], []
    for p, (subjects, group) in enumerate(sorted(by_subjects.items())):
        pid = subjects[0] if len(subjects) == 1 else f"shared-{p}"
        ids = [f"{pid}/{j}" for j in range(len(group))]  # (short: the plant's config has ~4N of them)
        rules += [{"id": rid, **rule} for rid, rule in zip(ids, group)]
        policies.append({"id": pid, "rules": ids, "subjects": list(subjects)})
    named = sorted({s for p in policies for s in p["subjects"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": s, "cert_common_names": [s]} for s in named],
        "policies": policies,
    }
