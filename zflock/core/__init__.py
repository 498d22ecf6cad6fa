"""The pure core: the math every role shares, importing no zenoh, msgpack or rerun.

    types       values that cross roles (Measurement, AgentOutput, LeaderState, ...)
    models      Lagrange models (EL-dyn): truth M, C, g and the regressor Y (P3)
    potentials  V_ij and ∂V_ij/∂q_i (the paper's and a smooth one)
    graph       the proximity graph Ḡ(t), H = L_F + Λ, λmin, leader reachability
    scenario    TOML → frozen, validated Scenario
    record      the per-round log record

The role step functions that use them live beside their processes: agent/law.py,
plant/dynamics.py, leader/trajectories.py.
"""
