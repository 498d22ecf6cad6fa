"""Running and supervising a run: the run directory and its summary (runner), the
in-process run (inproc), the distributed run (distributed/), the fork server, process
groups, health samples, progress and the terminal's keys (console)."""
