"""AnyD ("Learning to Drive Anywhere", CoRL 2023) in PyTorch: the geo-conditional model, its
baselines, the trainer, the evaluation and the ONNX export of the three-seed ensemble.

Modules follow the data's path: ``regions`` (region map reader) → ``data`` (frames, labels, region
index per frame) → ``model`` / ``losses`` → ``train`` → ``evaluate`` / ``export``.
"""

COMMANDS = ("left", "forward", "right")
"""Navigation commands in branch order (the ONNX ``command`` one-hot and output branch order)."""

N_WAYPOINTS = 5
WAYPOINT_STEP_S = 0.5
