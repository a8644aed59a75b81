"""anyd_bench: a multi-city driving benchmark with known ground truth.

A simple 3-D road world per city (a street grid per neighbourhood, traffic lights, parked and
queued vehicles), a rule-based ego driver whose behaviour depends on the place (side of the road,
turn on red, turn radii, neighbourhood speed norms), and a numpy pinhole-camera rasteriser. Every
frame comes with the exact future ego path under each of the three navigation commands.

Modules follow the data's path: ``cities`` (the city table, local projection) → ``behaviour``
(per-city driving rules, path geometry, speed law) → ``scene`` (street grid, lights, drives) →
``render`` (frames, through ``camera`` under ``conditions``) → ``generate`` (splits, pool, videos, traces; the CLI).
"""

GENERATOR_VERSION = "anyd_bench 2.0.0"
"""Written into ``dataset.json``; bump it whenever the same seed would produce different data."""

COMMANDS = ("left", "forward", "right")
"""Navigation commands in branch order: the truth's ``waypoints`` keys, the models' branches, the ONNX
``command`` one-hot and output branch order (``anyd_train`` imports them from here; the Rust side
checks the exported models' ``anyd.commands`` against its own ``COMMANDS``)."""

N_WAYPOINTS = 5
WAYPOINT_STEP_S = 0.5
