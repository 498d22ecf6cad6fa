"""The orchestrator's telemetry intake on its own, without Zenoh: the plant's telemetry
(plant/telemetry.py ``TelemetryOut``, the records of an in-process run) handed over as
bytes, in any order, is taken whole and in round order; a part of another run is
rejected; a batch that never comes is named by the verdict."""
from __future__ import annotations

import random

import numpy as np
import pytest
from conftest import make_scenario

from orchestrator.run.distributed.telemetry import TelemetryIntake
from orchestrator.run.inproc import iter_rounds
from plant.telemetry import TelemetryOut
from test_plant_parts import Sender  # the plant's telemetry sender, keeping what is sent
from zflock.core.record import CONTROL_KEYS, STATE_KEYS
from zflock.net import wire

RUN = "r-intake"


class Writer:
    def __init__(self):
        self.records: list[dict] = []

    def write_many(self, records, columns=None):
        self.records.extend(records)


@pytest.fixture(scope="module")
def run():
    sc = make_scenario("paper-case-3", ["scenario.duration_s=0.3"])
    records = list(iter_rounds(sc))
    out = TelemetryOut(Sender(), RUN, batch_rounds=7, max_age_s=1e9)
    for rec in records:
        out.log_record(rec)
    out.flush()
    return sc, records, out.sender.batches


def _intake(sc, rejects):
    return TelemetryIntake(RUN, "telemetry", wire.Dims.of(sc), sc.rounds, wire.Limits.of(sc, RUN), tolerant=False,
                           policy="abort", note_reject=lambda key, why, payload=None: rejects.append(why),
                           log_line=lambda *a: None)


def test_every_record_is_taken_once_in_round_order_whatever_order_the_parts_come_in(run):
    sc, records, batches = run
    parts = [p for batch in batches for p in batch]
    random.Random(7).shuffle(parts)
    rejects: list[str] = []
    intake = _intake(sc, rejects)
    intake.writer = Writer()
    for payload in parts + parts[:3]:  # and a few delivered twice
        intake.handle(payload)
    intake.finish(len(batches))
    assert rejects == [] and intake.record_problems == []
    assert intake.rounds_logged == sc.rounds and intake.final_logged
    assert [r["k"] for r in intake.writer.records] == [r["k"] for r in records]
    for got, want in zip(intake.writer.records, records):
        for key in STATE_KEYS + CONTROL_KEYS:  # (the final record has no controls)
            assert (key in got) == (key in want) and (key not in want or np.array_equal(got[key], want[key])), key
    assert intake.verdict_problems(wire.Event("finished", "info", "", "plant", sc.rounds, None, {}), None) == []


def test_a_part_of_another_run_is_rejected_and_a_batch_that_never_comes_is_named(run):
    sc, records, batches = run
    rejects: list[str] = []
    intake = _intake(sc, rejects)
    intake.writer = Writer()
    intake.handle(wire.encode_telemetry([b"x"], 0, 0, 0, "another-run")[0])
    assert len(rejects) == 1 and "another-run" in rejects[0] and intake.rounds_logged == 0
    for batch in batches[:1] + batches[2:]:  # batch 1 lost
        for payload in batch:
            intake.handle(payload)
    intake.finish(len(batches))
    problems = intake.verdict_problems(wire.Event("finished", "info", "", "plant", sc.rounds, None, {}), None)
    assert any("telemetry batch 1 lost" in p for p in problems), problems
    assert intake.rounds_logged < sc.rounds
