"""Shared test helpers and fixtures."""
import pytest

from zflock.scenario import apply_overrides, read_raw, scenario_from_dict


def make_scenario(name: str, overrides=(), tables: dict | None = None):
    """A shipped scenario with whole tables replaced (``tables``) and then ``--set`` style
    overrides applied, validated like any scenario."""
    raw = read_raw(name)
    for key, value in (tables or {}).items():
        raw[key] = value
    return scenario_from_dict(apply_overrides(raw, list(overrides)))


@pytest.fixture
def run_ids():
    """Unique run ids for a test's distributed runs; afterwards, no process of them is left."""
    from distributed_helpers import assert_no_leftovers, unique_run_id

    ids: list[str] = []

    def new(tag: str) -> str:
        ids.append(unique_run_id(tag))
        return ids[-1]

    yield new
    assert_no_leftovers(ids)
