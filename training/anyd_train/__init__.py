"""AnyD ("Learning to Drive Anywhere", CoRL 2023) in PyTorch: the geo-conditional model, its
baselines, the trainer, the evaluation and the ONNX export of the three-seed ensemble.

Modules follow the data's path: ``regions`` (region map reader) → ``data`` (frames, labels, region
index per frame) → ``model`` / ``losses`` → ``engine`` (the epoch loop and a run's checkpoints, which
the commands ``train`` and ``finetune`` share; their defaults are ``recipe``'s) → ``evaluate`` /
``export``.
"""

# One home for the command names: the benchmark (the lower layer: ``anyd_train`` runs it, never the
# other way round) defines them, and the exported models' branch order follows.
from anyd_bench import COMMANDS  # noqa: F401

N_WAYPOINTS = 5
WAYPOINT_STEP_S = 0.5
