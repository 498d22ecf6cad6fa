"""Shared test helpers."""
from zflock.scenario import apply_overrides, read_raw, scenario_from_dict


def make_scenario(name: str, overrides=(), tables: dict | None = None):
    """A shipped scenario with whole tables replaced (``tables``) and then ``--set`` style
    overrides applied, validated like any scenario."""
    raw = read_raw(name)
    for key, value in (tables or {}).items():
        raw[key] = value
    return scenario_from_dict(apply_overrides(raw, list(overrides)))
