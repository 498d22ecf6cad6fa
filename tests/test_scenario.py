"""Scenarios: shipped files load; bad input fails at load naming the field and value;
overrides are validated like the file; a written scenario reloads identical."""
import numpy as np
import pytest

from zflock.core.scenario import (
    ScenarioError, load_scenario, read_raw, scenario_from_dict, scenario_names, write_scenario,
)


def test_shipped_scenarios_load():
    names = scenario_names()
    assert {"paper-case-1", "paper-case-2", "paper-case-3"} <= set(names)
    large = [load_scenario(n) for n in names if load_scenario(n).n_followers >= 12]
    assert large, "a scenario with 12 or more followers is shipped"
    for n in names:
        sc = load_scenario(n)
        assert sc.rounds == round(sc.duration_s / sc.dt_s)


def test_paper_numbers():
    sc = load_scenario("paper-case-1")
    assert [f.theta[0] for f in sc.followers] == [35.0, 40.0, 45.0, 50.0]  # m_i = 30 + 5 i
    np.testing.assert_array_equal(sc.leader.q0_m, [-80, 200, 0])
    np.testing.assert_array_equal(sc.follower(3).q0_m, [100, -100, 0])
    assert sc.law.kind == "A" and sc.law.gamma == 0.04
    np.testing.assert_array_equal(sc.follower(1).Gamma, 5 * np.eye(1))
    c3 = load_scenario("paper-case-3")
    assert c3.law.kind == "C" and c3.follower(2).gamma1 == 0.003 and c3.follower(2).gamma2 == 0.003
    assert c3.law.sign == "tanh" and c3.law.tanh_gain == 1000.0


@pytest.mark.parametrize(
    "override,field,value",
    [
        ("law.kind='D'", "law.kind", "D"),
        ("law.gamma=-1.0", "law.gamma", -1.0),
        ("scenario.dt_s=0.0", "scenario.dt_s", 0.0),
        ("law.Gamma=[[1.0, 2.0], [2.0, 1.0]]", "law.Gamma", [[1.0, 2.0], [2.0, 1.0]]),
        ("law.Gamma=-5.0", "law.Gamma", -5.0),
        ("followers.2.theta=[-3.0]", "followers.2.theta", [-3.0]),
        ("followers.2.q0_m=[1.0, 2.0]", "followers.2.q0_m", [1.0, 2.0]),
        ("followers.2.q0_m=[-80.0, 90.0, 0.0]", "followers.2.q0_m", [-80.0, 90.0, 0.0]),
        ("law.gamm=0.1", "law.gamm", 0.1),
        ("model.kind='warp'", "model.kind", "warp"),
        ("leader.velocity_m_s=[0.1, 'x', 0.2]", "leader.velocity_m_s", [0.1, "x", 0.2]),
        ("potential.d_bar_m=300.0", "potential", None),
        ("graph.sensing_radius_m=nan", "graph.sensing_radius_m", None),
    ],
)
def test_bad_field_is_named(override, field, value):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-case-1", [override])
    assert exc.value.field == field
    assert field in str(exc.value)
    if value is not None:
        assert repr(value) in str(exc.value)


def test_unknown_table_and_missing_field():
    raw = read_raw("paper-case-1")
    raw["lawz"] = {}
    with pytest.raises(ScenarioError, match="lawz"):
        scenario_from_dict(raw)
    raw = read_raw("paper-case-1")
    del raw["followers"][0]["q0_m"]
    with pytest.raises(ScenarioError, match="followers.1.q0_m"):
        scenario_from_dict(raw)


def test_unknown_scenario_lists_shipped():
    with pytest.raises(ScenarioError, match="paper-case-1"):
        load_scenario("no-such-case")


def test_overrides_apply_and_roundtrip(tmp_path):
    sc = load_scenario("paper-case-2", ["scenario.duration_s=12.5", "law.alpha=0.06", "followers.3.theta_hat0=[44.0]"])
    assert sc.duration_s == 12.5 and sc.law.alpha == 0.06
    np.testing.assert_array_equal(sc.follower(3).theta_hat0, [44.0])
    np.testing.assert_array_equal(sc.follower(2).theta_hat0, [20.0])
    write_scenario(sc, tmp_path / "s.toml")
    again = load_scenario(tmp_path / "s.toml")
    assert again.digest == sc.digest and again.law == sc.law
    assert load_scenario("paper-case-2").digest != sc.digest


def test_a_directory_or_an_unreadable_file_is_named_not_a_traceback(tmp_path):
    with pytest.raises(ScenarioError, match="is not a file"):
        load_scenario(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[scenario]\nname = \"\xe9\"\n")
    with pytest.raises(ScenarioError, match="cannot be read"):
        load_scenario(bad)
