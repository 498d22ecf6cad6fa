"""The generated access control (zflock/net/security.py ``access_control``) grants each
process exactly what the exhaustive construction it replaced granted: every flow of the run
visited for every process, one rule per (peer, flow, message).  That construction is kept
here, verbatim, as the oracle, over the run's one table of flows (``flows``).
The new one visits only the flows the process takes part
in (O(1) for a follower) and writes rules shared by several peers once; both are compared
as Zenoh reads a config — the set of (certificate common name, flow, message, key
expression) it allows, policies × subjects × rules × flows × messages × key expressions."""
import json

import pytest
import zenoh

from zflock.net.keys import RunKeys
from zflock.net.security import (
    MONITOR, Identity, access_control, flows, flows_seen_by, subscriptions,
)

# ----------------------------------------------------------------------------- the oracle


def _includes(expr: str, key: str) -> bool:
    return zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key))


def _oracle_access_control(me: Identity) -> dict:
    """The exhaustive builder: every flow of the run, for every process."""
    keys = RunKeys(me.run_id)
    allowed: dict[tuple[str, str, str], set[str]] = {}

    def allow(subject, flow, message, exprs):
        allowed.setdefault((subject, flow, message), set()).update(exprs)

    for f in flows(keys, me.n_followers):
        put, declare = (("liveliness_token", "declare_liveliness_subscriber") if f.token
                        else ("put", "declare_subscriber"))
        pick = 1 if f.token else 0
        if f.sender == me.name:
            for r in f.receivers:
                allow(r, "egress", put, [f.key])
                allow(r, "ingress", declare, [s for s in subscriptions(keys, r)[pick] if _includes(s, f.key)])
        elif me.name in f.receivers:
            allow(f.sender, "ingress", put, [f.key])
            allow(f.sender, "egress", declare, [s for s in subscriptions(keys, me.name)[pick] if _includes(s, f.key)])
    rules, policies = [], {}
    for (subject, flow, message), exprs in sorted(allowed.items()):
        rid = f"{subject}-{flow}-{message}"
        rules.append({"id": rid, "messages": [message], "flows": [flow], "permission": "allow",
                      "key_exprs": sorted(exprs)})
        policies.setdefault(subject, []).append(rid)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": s, "cert_common_names": [s]} for s in policies],
        "policies": [{"id": s, "rules": r, "subjects": [s]} for s, r in policies.items()],
    }


# ----------------------------------------------------------------------------- as Zenoh reads it


def granted(acl: dict) -> set[tuple[str, str, str, str]]:
    """(certificate common name, flow, message, key expression) that ``acl`` allows — its
    policies expanded as Zenoh's policy enforcer does — after checking what Zenoh checks:
    unique rule, subject and policy ids, every id a policy names defined, nothing but allow
    rules under default deny."""
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert len(rules) == len(acl["rules"]) and len(subjects) == len(acl["subjects"])
    pids = [p["id"] for p in acl["policies"] if "id" in p]
    assert len(set(pids)) == len(pids)
    out = set()
    for pol in acl["policies"]:
        assert pol["rules"] and pol["subjects"]
        for sid in pol["subjects"]:
            for rid in pol["rules"]:
                r = rules[rid]
                assert r["permission"] == "allow"
                for cn in subjects[sid]["cert_common_names"]:
                    out |= {(cn, flow, msg, key) for flow in r["flows"] for msg in r["messages"]
                            for key in r["key_exprs"]}
    return out


def _names(n: int) -> list[str]:
    return (["plant", "leader", "orchestrator", MONITOR]
            + [f"agent-{i}" for i in sorted({1, 2, (n + 1) // 2, n})] + [f"agent-{n + 1}"])  # (+1: not of this run)


@pytest.mark.parametrize("n", [1, 2, 5, 16, 64])
def test_each_process_is_granted_what_the_exhaustive_construction_granted(n):
    for name in _names(n):
        me = Identity(name, f"r-oracle-{n}", n)
        new, old = access_control(me), _oracle_access_control(me)
        assert granted(new) == granted(old), name
        assert all(s["cert_common_names"] == [s["id"]] for s in new["subjects"])


def test_the_plant_and_orchestrator_configs_are_smaller_and_a_followers_does_not_grow_with_n():
    run = "r-size"
    sizes = {}
    for n in (16, 256):
        for name in ("plant", "orchestrator", "agent-1", "leader"):
            me = Identity(name, run, n)
            new, old = access_control(me), _oracle_access_control(me)
            sizes[name, n] = (len(new["rules"]), len(old["rules"]), len(json.dumps(new)), len(json.dumps(old)))
    for name in ("agent-1", "leader"):  # O(1): the flows it takes part in, whatever the flock's size
        assert sizes[name, 16][0] == sizes[name, 256][0]
        assert len(flows_seen_by(RunKeys(run), 16, name)) == len(flows_seen_by(RunKeys(run), 256, name)) == 5
    for name in ("plant", "orchestrator"):  # the rules every peer holds alike are written once
        new_rules, old_rules, new_text, old_text = sizes[name, 256]
        assert new_rules < 0.6 * old_rules and new_text < 0.6 * old_text, (name, sizes[name, 256])


def test_flows_seen_by_are_the_runs_flows_that_involve_the_process():
    keys, n = RunKeys("r-flows"), 7
    every = flows(keys, n)
    for name in _names(n):
        mine = flows_seen_by(keys, n, name)
        sent = [f for f in every if f.sender == name]
        received = [(f.sender, f.key, f.token) for f in every if f.sender != name and name in f.receivers]
        assert sorted((f.key for f in mine if f.sender == name)) == sorted(f.key for f in sent)
        assert all(f in sent for f in mine if f.sender == name)
        assert sorted((f.sender, f.key, f.token) for f in mine if f.sender != name) == sorted(received)
        assert all(f.receivers == (name,) for f in mine if f.sender != name)


def test_zenoh_opens_a_session_with_the_compact_config():
    for name in ("plant", "orchestrator", "agent-2"):
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("access_control", json.dumps(access_control(Identity(name, "r-open", 3))))
        with zenoh.open(cfg):
            pass

