"""The analysis of runs: metrics (the figures of merit, Lyapunov V, graph checks), compare
(two runs side by side), reference (the continuous closed loop by scipy), figures
(matplotlib)."""
