"""Export trained checkpoints to ONNX in the anyd model convention, and check them in onnxruntime.

    python -m anyd_train.export --ckpt .anyd/runs/anyd-s0 --regions data/regions.json \\
        --out data/models/anyd-seed0.onnx
    # or all three seeds at once, plus data/models/ensemble.toml:
    python -m anyd_train.export --ckpt .anyd/runs/anyd-s0 --ckpt .anyd/runs/anyd-s1 \\
        --ckpt .anyd/runs/anyd-s2 --regions data/regions.json --out-dir data/models
    # the region map changed but kept its vocabulary: rewrite only the metadata
    python -m anyd_train.export --metadata-only data/models/anyd-seed0.onnx --regions data/regions.json
    # the calibrated default filter (anyd_train.ssl's calibrate step does this):
    python -m anyd_train.export --ensemble-toml data/models/ensemble.toml --calibration CALIBRATED/summary.json \\
        --calibration-source "validation split, without GPS"

Inputs ``image`` [N,3,H,W] RGB 0..1, ``command`` [N,3] one-hot, ``speed`` [N] m/s, ``region`` [N]
int64; output ``waypoints`` [N,3,5,2]. Opset 17, dynamic batch axis, weights inside the file,
``anyd.*`` metadata. Every export is reloaded in onnxruntime and compared with PyTorch (max abs
diff printed, must be ≤ 1e-4) on frames of several batch sizes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from . import COMMANDS, N_WAYPOINTS, WAYPOINT_STEP_S
from .model import MEAN, STD, DrivingModel
from .regions import RegionMap, RegionMapError
from .engine import load_checkpoint

OPSET = 17
MAX_ABS_DIFF = 1e-4
INPUTS = ("image", "command", "speed", "region")


class ExportError(RuntimeError):
    pass


class OnnxInterface(torch.nn.Module):
    """The ONNX signature. ``command`` is part of it (the convention feeds it) but the model
    outputs all three branches; the exporter drops unused inputs, so it is re-added afterwards."""

    def __init__(self, model: DrivingModel):
        super().__init__()
        self.model = model

    def forward(self, image, command, speed, region):
        return self.model(image, speed, region).waypoints


def metadata(ckpt: dict, region_map: RegionMap) -> dict[str, str]:
    cfg = ckpt["config"]
    from .model import ModelConfig

    return {
        "anyd.schema": "anyd.model/1",
        "anyd.region_vocabulary": json.dumps(region_map.vocabulary),
        "anyd.region_map_hash": region_map.content_hash,
        "anyd.input_size": json.dumps(list(cfg["input_size"])),
        "anyd.channel_order": "RGB",
        "anyd.normalization": json.dumps({"input_scale": "0..1", "mean": list(MEAN), "std": list(STD), "applied": "inside_model"}),
        "anyd.commands": json.dumps(list(COMMANDS)),
        "anyd.waypoint_units": "m",
        "anyd.waypoint_step_s": str(WAYPOINT_STEP_S),
        "anyd.waypoints": str(N_WAYPOINTS),
        "anyd.seed": str(ckpt["seed"]),
        "anyd.train_data_sha256": ckpt["train_data_sha256"],
        "anyd.val_ade": f"{ckpt['val']['ade']:.4f}",
        "anyd.val_fde": f"{ckpt['val']['fde']:.4f}",
        "anyd.architecture": ModelConfig.from_dict(cfg).architecture,
        "anyd.backbone": cfg.get("backbone", "small-cnn"),
    }


def set_metadata(model: onnx.ModelProto, props: dict[str, str]) -> None:
    keep = [p for p in model.metadata_props if p.key not in props]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for k, v in props.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))


def example_inputs(n: int, size: tuple[int, int], n_regions: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "image": rng.random((n, 3, *size), dtype=np.float32),
        "command": np.eye(3, dtype=np.float32)[rng.integers(0, 3, n)],
        "speed": rng.uniform(0, 20, n).astype(np.float32),
        "region": rng.integers(0, n_regions, n).astype(np.int64),
    }


def check_against_torch(path: Path, model: DrivingModel, n_regions: int) -> float:
    """Max abs difference between onnxruntime and PyTorch over batches of 1, 7 and 32."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    if names != list(INPUTS):
        raise ExportError(f"{path}: inputs are {names}, expected {list(INPUTS)}")
    worst = 0.0
    model.eval()
    for i, n in enumerate((1, 7, 32)):
        feed = example_inputs(n, tuple(model.cfg.input_size), n_regions, seed=i)
        (got,) = sess.run(["waypoints"], feed)
        with torch.no_grad():
            want = model(torch.from_numpy(feed["image"]), torch.from_numpy(feed["speed"]), torch.from_numpy(feed["region"])).waypoints.numpy()
        if got.shape != (n, len(COMMANDS), N_WAYPOINTS, 2):
            raise ExportError(f"{path}: output shape {got.shape} for batch {n}")
        worst = max(worst, float(np.abs(got - want).max()))
    return worst


def export_checkpoint(ckpt_path: str | Path, region_map: RegionMap, out: str | Path) -> dict:
    """Export one checkpoint; returns {"path", "max_abs_diff", "bytes"}. Refuses a checkpoint whose
    region vocabulary is not the map's."""
    model, ckpt = load_checkpoint(ckpt_path)
    region_map.check_vocabulary(ckpt["vocabulary"], f"checkpoint {ckpt_path}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    size = tuple(model.cfg.input_size)
    ex = example_inputs(2, size, len(region_map), seed=0)
    args = tuple(torch.from_numpy(ex[k]) for k in INPUTS)
    tmp = out.with_suffix(".tmp.onnx")
    with warnings.catch_warnings():
        # The TorchScript exporter (dynamo=False: no onnxscript needed) warns that it is deprecated.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            OnnxInterface(model).eval(), args, str(tmp), dynamo=False, opset_version=OPSET,
            input_names=list(INPUTS), output_names=["waypoints"],
            dynamic_axes={k: {0: "batch"} for k in (*INPUTS, "waypoints")}, do_constant_folding=True,
        )
    proto = onnx.load(str(tmp))
    if "command" not in [i.name for i in proto.graph.input]:
        proto.graph.input.insert(1, helper.make_tensor_value_info("command", TensorProto.FLOAT, ["batch", len(COMMANDS)]))
    set_metadata(proto, metadata(ckpt, region_map))
    proto.doc_string = "AnyD driving policy (anyd_train); see anyd.* metadata."
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(tmp), save_as_external_data=False)
    diff = check_against_torch(tmp, model, len(region_map))
    print(f"{out}: onnxruntime vs PyTorch max abs diff {diff:.2e} (batches 1, 7, 32)", file=sys.stderr)
    if not diff <= MAX_ABS_DIFF:
        tmp.unlink()
        raise ExportError(f"{out}: onnxruntime output differs from PyTorch by {diff:.2e} > {MAX_ABS_DIFF}")
    tmp.replace(out)
    return {"path": str(out), "max_abs_diff": diff, "bytes": out.stat().st_size, "seed": ckpt["seed"]}


def rewrite_metadata(path: str | Path, region_map: RegionMap) -> None:
    """Point an exported model at a rebuilt region map with the same vocabulary."""
    proto = onnx.load(str(path))
    props = {p.key: p.value for p in proto.metadata_props}
    if "anyd.region_vocabulary" not in props:
        raise ExportError(f"{path}: no anyd.region_vocabulary metadata: not an anyd model")
    region_map.check_vocabulary(json.loads(props["anyd.region_vocabulary"]), f"model {path}")
    set_metadata(proto, {"anyd.region_map_hash": region_map.content_hash})
    onnx.save(proto, str(path))


def write_ensemble(out_dir: Path, members: list[str], calibration: dict | None = None) -> Path:
    """``ensemble.toml``: the members, and the calibrated default filter when given."""
    path = out_dir / "ensemble.toml"
    lines = ["# Three-seed AnyD ensemble for pseudo-labelling (written by python -m anyd_train.export).",
             "# Paths are relative to this file; confidence = variance across members.",
             "members = [" + ", ".join(json.dumps(m) for m in members) + "]", ""]
    if calibration:
        lines += ["# The default filter of `anyd pseudolabel run`: keep labels with score <= max_variance (m²),",
                  "# the largest threshold whose kept labels on the calibration frames have ADE <= target_ade (m).",
                  "# A run whose median score is above 2 × score_p50 is warned that its frames are unlike these.",
                  "[calibration]"]
        lines += [f"{k} = {json.dumps(v)}" for k, v in calibration.items()]
        lines.append("")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)
    return path


def read_members(ensemble_toml: Path) -> list[str]:
    with ensemble_toml.open("rb") as f:
        return list(tomllib.load(f)["members"])


def calibration_from_summary(summary_path: str | Path, source: str) -> dict:
    """The ``[calibration]`` table from the ``summary.json`` of ``anyd pseudolabel run --calibrate``
    over the calibration frames only (its score quantiles are theirs).

    >>> s = {"filter": {"calibrate": {"labelled": "val.jsonl", "target_ade": 0.3}}, "threshold": 0.02,
    ...      "labels": 300, "kept": 120, "score_quantiles": {"p50": 0.025, "p90": 0.2},
    ...      "calibration": {"chosen": {"ade": 0.29}}}
    >>> import tempfile, os; p = os.path.join(tempfile.mkdtemp(), "summary.json"); _ = open(p, "w").write(json.dumps(s))
    >>> calibration_from_summary(p, "val")
    {'max_variance': 0.02, 'target_ade': 0.3, 'score_p50': 0.025, 'score_p90': 0.2, 'source': 'val', 'labels': 300, 'kept_fraction': 0.4, 'kept_ade': 0.29}
    """
    s = json.loads(Path(summary_path).read_text())
    cal = s.get("filter", {}).get("calibrate") if isinstance(s.get("filter"), dict) else None
    if cal is None:
        raise ExportError(f"{summary_path}: not the summary of a `--calibrate` run (filter {s.get('filter')!r})")
    if s.get("threshold") is None:
        raise ExportError(f"{summary_path}: no threshold reached the target ADE {cal['target_ade']} m; "
                          "choose a larger --target-ade")
    q = s["score_quantiles"]
    return {"max_variance": s["threshold"], "target_ade": cal["target_ade"], "score_p50": q["p50"], "score_p90": q["p90"],
            "source": source, "labels": s["labels"], "kept_fraction": round(s["kept"] / s["labels"], 6),
            "kept_ade": round(s["calibration"]["chosen"]["ade"], 6)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.export", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", action="append", default=[], help="run directory or model.pt (repeatable)")
    p.add_argument("--regions", help="the region map the models will be used with (required but with --ensemble-toml)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", help="output .onnx (one --ckpt)")
    g.add_argument("--out-dir", help="write anyd-seed<S>.onnx per --ckpt and ensemble.toml here")
    g.add_argument("--metadata-only", nargs="+", metavar="ONNX", help="only update anyd.region_map_hash of these models")
    g.add_argument("--ensemble-toml", help="with --calibration: the ensemble.toml to write the calibrated filter into")
    p.add_argument("--calibration", metavar="SUMMARY.json",
                   help="summary.json of `anyd pseudolabel run --calibrate LABELS --target-ade A` over the calibration "
                        "frames only: its threshold becomes the ensemble's default filter")
    p.add_argument("--calibration-source", default="", help="what the calibration frames were, for the record")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    try:
        if args.ensemble_toml:
            if not args.calibration:
                p.error("--ensemble-toml needs --calibration")
            path = Path(args.ensemble_toml)
            cal = calibration_from_summary(args.calibration, args.calibration_source)
            write_ensemble(path.parent, read_members(path), cal)
            print(f"{path}: [calibration] max_variance = {cal['max_variance']} (target ADE {cal['target_ade']} m, "
                  f"keeps {cal['kept_fraction']:.1%} of {cal['labels']} calibration labels)", file=sys.stderr)
            return 0
        if not args.regions:
            p.error("--regions is required")
        region_map = RegionMap.load(args.regions)
        if args.metadata_only:
            for m in args.metadata_only:
                rewrite_metadata(m, region_map)
                print(f"{m}: anyd.region_map_hash = {region_map.content_hash}", file=sys.stderr)
            return 0
        if not args.ckpt:
            p.error("--ckpt is required")
        if args.out:
            if len(args.ckpt) != 1:
                p.error("--out takes exactly one --ckpt; use --out-dir for several")
            export_checkpoint(args.ckpt[0], region_map, args.out)
            return 0
        out_dir = Path(args.out_dir)
        results = [export_checkpoint(c, region_map, out_dir / f"anyd-seed{load_checkpoint(c)[1]['seed']}.onnx") for c in args.ckpt]
        names = [Path(r["path"]).name for r in results]
        if len(set(names)) != len(names):
            raise ExportError(f"two checkpoints have the same seed: {names}")
        print(f"wrote {write_ensemble(out_dir, names)}", file=sys.stderr)
    except (RegionMapError, ExportError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
