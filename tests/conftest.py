"""Shared test helpers and fixtures."""
import subprocess
import sys
from pathlib import Path

import pytest

from zflock.core.scenario import apply_overrides, read_raw, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]


def zflock(*args, timeout=120, **kw):
    """``zflock ARGS`` as a user runs it (``python -m orchestrator``), from the repository."""
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=kw.pop("cwd", ROOT), **kw)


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
