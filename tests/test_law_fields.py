"""A scenario field that the chosen law or model never reads is an error naming the law
(or the model): an override that changes nothing must not pass for one that did."""
import json
import re
import shlex
from pathlib import Path

import pytest

from conftest import ROOT, make_scenario, zflock
from orchestrator.run.inproc import iter_rounds
from zflock.core.scenario import ScenarioError, load_scenario, scenario_names

CASE = {"A": "paper-case-1", "B": "paper-case-2", "C": "paper-case-3"}

# (field override, the laws whose step function reads it) — from agent/law.py's _rates and
# agent_init: γ in law A's v̇ only; α in law B's only; γ_1i, γ_2i, the dead-zone and the
# initial gains α_ij(0), β_i(0) in law C's adaptive gains only; sgn/tanh in B and C.
LAW_ONLY = [
    ("law.gamma=0.05", "A"),
    ("law.alpha=0.05", "B"),
    ("law.gamma1=0.01", "C"),
    ("law.gamma2=0.01", "C"),
    ("law.deadzone=0.001", "C"),
    ("init.alpha0=0.2", "C"),
    ("init.beta0=0.2", "C"),
    ("followers.2.gamma1=0.01", "C"),
    ("followers.2.gamma2=0.01", "C"),
    ("followers.2.alpha0=0.2", "C"),
    ("followers.2.beta0=0.2", "C"),
    ("law.sign='tanh'", "BC"),
    ("law.tanh_gain=50.0", "BC"),
]


@pytest.mark.parametrize("override,laws", LAW_ONLY, ids=[o.split("=")[0] for o, _ in LAW_ONLY])
@pytest.mark.parametrize("law", "ABC")
def test_a_field_applies_only_to_the_laws_that_read_it(override, laws, law):
    field = override.split("=")[0]
    if law in laws:
        load_scenario(CASE[law], [override])  # accepted
        return
    with pytest.raises(ScenarioError) as exc:
        load_scenario(CASE[law], [override])
    assert exc.value.field == field
    assert f"does not apply to law {law}" in str(exc.value)


def test_the_issue_example_names_law_b():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-case-3", ["law.alpha=0.05"])
    assert str(exc.value) == ("scenario field 'law.alpha' = 0.05: does not apply to law C (it is law B's gain α)")


def test_fields_that_apply_change_the_run():
    """The other side of the rule: every accepted law-only field is read by its law (the
    run differs from one without it), so the list above leaves out no law that reads one.
    (law.sign='tanh' is what the shipped B and C use already: test_law covers sgn.)"""
    def final(case, overrides):
        return list(iter_rounds(make_scenario(case, ["scenario.duration_s=2.0", *overrides])))[-1]["qd"]

    for override, laws in LAW_ONLY:
        if override.startswith("law.sign"):
            continue
        for law in laws:
            assert (final(CASE[law], [override]) != final(CASE[law], [])).any(), (override, law)


def test_tanh_gain_needs_the_tanh_sign():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-case-2", ["law.sign='sgn'"])
    assert exc.value.field == "law.tanh_gain" and "law.sign = 'tanh'" in str(exc.value)


@pytest.mark.parametrize("model,override", [("lvlh", "model.dof=2"), ("double_integrator", "model.r0_m=7.0e6")])
def test_a_model_field_the_model_does_not_have_names_the_model(model, override):
    tables = None if model == "lvlh" else {"model": {"kind": "double_integrator", "dof": 3}}
    with pytest.raises(ScenarioError) as exc:
        make_scenario("paper-case-1", [override], tables)
    assert exc.value.field == override.split("=")[0] and f"model '{model}'" in str(exc.value)


@pytest.mark.slow
def test_check_reports_theorem2_for_law_b_only():
    for law, case in CASE.items():
        r = zflock("check", case, "--json")
        assert r.returncode == 0, r.stderr
        chk = json.loads(r.stdout)
        assert ("alpha_satisfies_theorem2" in chk) == (law == "B"), (law, sorted(chk))
        assert ("theorem2_alpha_bound" in chk) == (law == "B")


def test_shipped_scenarios_and_documented_overrides_load():
    """Every shipped scenario loads, and every `zflock run|check SCENARIO ... --set ...`
    command in the README and the docs is accepted by its scenario."""
    for name in scenario_names():
        load_scenario(name)
    texts = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    found = 0
    for path in texts:
        for line in Path(path).read_text().splitlines():
            m = re.search(r"zflock (?:run|check) (\S+)([^`|]*--set [^`|]*)", line)
            if not m:
                continue
            words = shlex.split(m.group(2))
            sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
            load_scenario(m.group(1), sets)  # raises naming the field if it does not apply
            found += 1
    assert found >= 2  # the README's and docs/reproduction.md's examples
