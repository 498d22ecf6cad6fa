"""The plant's truth: the true state it steps and the measurements it makes of it.

Round k's measurements are ``sense(plant_k, leader_k, sensing_k, params)`` (plant/dynamics.py:
perfect links, or the scenario's modelled impairments), encoded for the N followers in one
compiled call (``wire.MeasEncoder.encode_all``); the round's end stacks the followers' float
blocks (``Controls.from_blocks``) and steps the true state with their u.  Where the compiled
kernel can, the step and round k + 1's sensing are one call (``plant_step_and_measure``,
the same values).  Nothing here touches Zenoh: these are the in-process run's step functions
on the same values, so the distributed run equals it bit for bit.
"""
from __future__ import annotations

from plant.dynamics import plant_init, plant_step, plant_step_and_measure, sense, sensing_init
from zflock.core.types import Controls


class Truth:
    """The true state (``plant``), the leader state of the round it is at (``leader``), the
    link state (``sensing``) and the last round's measurements and faults.  Used by the
    round loop under its lock, twice a round: ``measure`` at its start, ``step`` at its end."""

    __slots__ = ("params", "codec", "p", "n_params", "plant", "leader", "sensing", "meas", "faults", "next_meas")

    def __init__(self, sc, params, dims, codec, leader0):
        self.params = params  # plant_params_from_scenario(sc)
        self.codec = codec  # a wire.MeasEncoder of the run
        self.p, self.n_params = dims.p, dims.n_params
        self.plant = plant_init(sc)  # round 0: the true q(0), q̇(0)
        self.sensing = sensing_init(params)
        self.leader = leader0  # the leader's state of round 0
        self.meas = self.faults = None
        self.next_meas = None  # round k + 1's measurements, sensed with the step when that applies

    def measure(self, k: int) -> list[bytes]:
        """Round k's measurements, one payload per follower (element i − 1: follower i)."""
        meas = self.next_meas
        if meas is not None and meas.round == k:  # sensed with the step: perfect links, no limit
            self.next_meas, faults = None, None
        else:
            meas, self.sensing, faults = sense(self.plant, self.leader, self.sensing, self.params)
        self.meas, self.faults = meas, faults
        return self.codec.encode_all(meas)  # N wire.encode_measurement in one compiled call

    def step(self, blocks: list, leader_next, answered) -> tuple:
        """The end of the round: the followers' float blocks stacked, the true state stepped
        to the next round (whose leader state is ``leader_next``).  Returns the round's
        values for its log record: ``(plant_k, leader_k, meas, controls, faults, answered)``."""
        controls = Controls.from_blocks(blocks, self.p, self.n_params)
        plant = self.plant
        done = (plant, self.leader, self.meas, controls, self.faults, answered)
        both = plant_step_and_measure(plant, controls.u, leader_next, self.params)
        if both is not None:  # the step and round k + 1's sensing in one compiled call (the same values)
            self.plant, self.next_meas = both
        else:
            self.plant = plant_step(plant, controls.u, self.params)
        self.leader = leader_next
        return done
