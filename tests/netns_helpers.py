"""Several "hosts" on one machine, for the tests that run across hosts (tests/test_multihost.py,
tests/test_cluster.py): two network namespaces joined by a veth pair (``two_namespaces``),
or any number on one switch — a bridge in a namespace of its own, each host's veth plugged
into it (``switched_namespaces``).  Needs root and ``ip`` (iproute2); without them the test
skips with the reason, or fails when ``ZFLOCK_REQUIRE_NETNS=1`` (CI)."""
from __future__ import annotations

import os
import secrets
import shutil
import subprocess

import pytest


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


def unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` command (install iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    return None


def _skip_or_fail(why: str) -> None:
    if os.environ.get("ZFLOCK_REQUIRE_NETNS") == "1":
        pytest.fail(f"ZFLOCK_REQUIRE_NETNS=1 but {why}")
    pytest.skip(why)


def two_namespaces(host_a: str, host_b: str, prefix: str = "zf"):
    """A generator (for a fixture) yielding the names of two namespaces A and B, addressed
    ``host_a`` and ``host_b`` (/24) on the two ends of a veth pair; on exit every process
    left in them is killed and both are deleted."""
    why = unavailable()
    if why:
        _skip_or_fail(why)
    tag = f"{prefix}{os.getpid() % 10000}{secrets.token_hex(2)}"  # interface names: at most 15 characters
    a, b = f"{tag}A", f"{tag}B"
    made = []
    try:
        for ns in (a, b):
            r = ip("netns", "add", ns)
            if r.returncode != 0:
                _skip_or_fail(f"cannot create a network namespace: {r.stderr.strip()}")
            made.append(ns)
        for step in [("link", "add", f"{tag}a", "type", "veth", "peer", "name", f"{tag}b"),
                     ("link", "set", f"{tag}a", "netns", a), ("link", "set", f"{tag}b", "netns", b),
                     ("-n", a, "addr", "add", f"{host_a}/24", "dev", f"{tag}a"),
                     ("-n", b, "addr", "add", f"{host_b}/24", "dev", f"{tag}b"),
                     ("-n", a, "link", "set", f"{tag}a", "up"), ("-n", b, "link", "set", f"{tag}b", "up"),
                     ("-n", a, "link", "set", "lo", "up"), ("-n", b, "link", "set", "lo", "up")]:
            r = ip(*step)
            assert r.returncode == 0, (step, r.stderr)
        yield a, b
    finally:
        _kill_and_delete(made)


def _kill_and_delete(namespaces: list[str]) -> None:
    for ns in namespaces:
        for pid in ip("netns", "pids", ns).stdout.split():
            try:
                os.kill(int(pid), 9)
            except (ProcessLookupError, ValueError):
                pass
        ip("netns", "del", ns)


def switched_namespaces(hosts: list[str], prefix: str = "zs"):
    """A generator (for a fixture) yielding the names of one namespace per address in
    ``hosts`` (/24), all on one switch: a bridge in a further namespace, each host's end of
    a veth pair in its namespace and the other end on the bridge — hosts that reach each
    other, and nothing else, as machines on a lab's switch.  On exit every process left in
    them is killed and all are deleted."""
    why = unavailable()
    if why:
        _skip_or_fail(why)
    tag = f"{prefix}{os.getpid() % 1000}{secrets.token_hex(2)}"  # interface names: at most 15 characters
    switch, names = f"{tag}S", [f"{tag}H{j}" for j in range(len(hosts))]
    made: list[str] = []
    try:
        for ns in (switch, *names):
            r = ip("netns", "add", ns)
            if r.returncode != 0:
                _skip_or_fail(f"cannot create a network namespace: {r.stderr.strip()}")
            made.append(ns)
        steps = [("-n", switch, "link", "add", "br0", "type", "bridge"), ("-n", switch, "link", "set", "br0", "up")]
        for j, (ns, addr) in enumerate(zip(names, hosts)):
            host_end, switch_end = f"{tag}h{j}", f"{tag}s{j}"
            steps += [("link", "add", host_end, "type", "veth", "peer", "name", switch_end),
                      ("link", "set", host_end, "netns", ns), ("link", "set", switch_end, "netns", switch),
                      ("-n", switch, "link", "set", switch_end, "master", "br0"),
                      ("-n", switch, "link", "set", switch_end, "up"),
                      ("-n", ns, "addr", "add", f"{addr}/24", "dev", host_end),
                      ("-n", ns, "link", "set", host_end, "up"), ("-n", ns, "link", "set", "lo", "up")]
        for step in steps:
            r = ip(*step)
            assert r.returncode == 0, (step, r.stderr)
        yield names
    finally:
        _kill_and_delete(made)
