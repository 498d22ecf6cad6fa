"""The live view: a run's telemetry, health and events in Rerun, laid out for the flock's
size (docs/monitor.md says what each view answers and how to read it).

    derive.py     what is shown, computed from records (pure numpy)
    layout.py     which views, from the run's meta (``Plan``), and the blueprint
    recorder.py   the ``Monitor``: the recording's lifecycle (sinks, viewer, worker, queue)
                  and each batch handed to the views below
    stream.py     what the views write through: time columns, scalars, pages, events
    world.py      the 3-D flock (points, arrows, spheres, trails) and its graph's edges
    series.py     the flocking series and the agents' estimates and gains
    faults.py     an impaired run's losses, saturations and follower lanes
    status.py     the health views, the status line and the events log
    viewers.py    the viewers it talks to: spawned, served, connected, headless

This package is the only part of the project that imports ``rerun``.
"""
from orchestrator.monitor.derive import (  # noqa: F401
    LINES_MAX, PAGE_SERIES, MonitorError, MonitorMeta, adjacency_from_neighbours, adjacency_from_positions,
    edge_label, edge_mask, edge_pairs, follower_colors, lambda_min_h, record_problem, to_3d,
)
from orchestrator.monitor.layout import TIMELINE_ROUND, TIMELINE_TIME, Plan, plan  # noqa: F401
from orchestrator.monitor.recorder import (  # noqa: F401
    APP_ID, CONSTANT_EVERY, LIVE_FLUSH_S, MODES, SAVE_FLUSH_S, SAVE_WORLD_HZ, Monitor,
)
from orchestrator.monitor.viewers import (  # noqa: F401
    DEFAULT_SPAWN_PORT, VIEWER_MEMORY_LIMIT, VIEWER_STOP, HeadlessViewer, display_problem, free_port,
    headless_problem, normalise_url, port_open, rerun_executable,
)

_free_port, _port_open = free_port, port_open  # the names tests and older code use
