"""Evaluate trained models on a labelled split: the paper's Table 2 (ADE/FDE per city and their
balanced average, per model), the same per command, and the ensemble's confidence (Spearman
correlation of variance with error, risk–coverage).

    python -m anyd_train.evaluate --data .anyd/bench --split test \\
        --run planner=.anyd/runs/planner-s0 --run concat=.anyd/runs/concat-s0 \\
        --run anyd=.anyd/runs/anyd-s0 --run anyd-city=.anyd/runs/anyd-city-s0 \\
        --ensemble data/models/ensemble.toml --regions data/regions.json --json .anyd/eval.json

Each ``--run NAME=DIR`` is evaluated with the region map it was trained with (recorded in the
checkpoint; ``NAME=DIR@MAP`` overrides it) and refused if the map's vocabulary differs.
``--ensemble`` takes the exported ONNX ensemble (``ensemble.toml``, run in onnxruntime, checked
against ``--regions``) or a comma-separated list of run directories.

Frames outside the labelled splits (the benchmark's unlabelled ``pool``, the sample in
``data/frames``) are evaluated from a manifest and a truth file instead of ``--data/--split``:

    python -m anyd_train.evaluate --manifest .anyd/bench/pool/manifest.jsonl \
        --truth .anyd/bench/pool_truth.jsonl --ensemble data/models/ensemble.toml --json pool.json

The ONNX ensemble path needs only onnxruntime, numpy, PIL and scipy: torch is imported only for
``--run`` and run-directory ensembles.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

import numpy as np

from . import COMMANDS, metrics
from .data import DataError, Split, _load_images, command_index, load_split, parse_waypoints, read_jsonl
from .regions import RegionMap, RegionMapError


def manifest_region(region_map: RegionMap, city: str, lat, lon) -> int:
    """A manifest frame's region as ``anyd pseudolabel run`` finds it: the map's region at the GPS
    position (any city's), else — no GPS, or GPS outside every city's extent — the city-level id."""
    if isinstance(lat, (int, float)) and isinstance(lon, (int, float)):
        hit = region_map.lookup(float(lat), float(lon))
        if hit is not None:
            return hit
    return region_map.city_region(city)


def load_manifest(
    manifest: str | Path, truth: str | Path, region_map: RegionMap, size, cache_dir: str | Path | None = None
) -> Split:
    """Frames of a pseudo-labelling manifest (``path`` relative to the manifest's directory, ``city``,
    ``lat``/``lon``, ``speed``, ``command``) joined by id with a truth file (``truth.jsonl``: ``id``,
    ``city``, ``command``, ``waypoints`` per command), in manifest order — the frames and order
    ``anyd pseudolabel run`` labels them in. Images are decoded with PIL as for training
    (``data._decode``); every manifest frame must have truth, and the truth no extra frames."""
    manifest, truth = Path(manifest), Path(truth)
    records, labels = read_jsonl(manifest), read_jsonl(truth)
    if not records:
        raise DataError(f"{manifest} lists no frames")
    by_id: dict[str, dict] = {}
    for rec in labels:
        if rec["id"] in by_id:
            raise DataError(f"{truth}: frame {rec['id']!r} appears twice")
        by_id[rec["id"]] = rec
    ids, cities, cmds, speeds, regions, wps, paths = [], [], [], [], [], [], []
    for n, rec in enumerate(records, 1):
        where = f"{manifest}:{n} (id {rec['id']!r})"
        lab = by_id.get(rec["id"])
        if lab is None:
            raise DataError(f"{where}: no truth in {truth}")
        city = rec.get("city") or lab.get("city")
        if not city or "path" not in rec:
            raise DataError(f"{where}: needs \"city\" and \"path\"")
        speed = rec.get("speed")
        if not isinstance(speed, (int, float)):
            raise DataError(f"{where}: \"speed\" must be a number, got {speed!r}")
        try:
            regions.append(manifest_region(region_map, city, rec.get("lat"), rec.get("lon")))
        except RegionMapError as err:
            raise DataError(f"{where}: {err}") from None
        ids.append(rec["id"])
        cities.append(city)
        cmds.append(command_index(lab.get("command", rec.get("command")), where))
        speeds.append(float(speed))
        wps.append(parse_waypoints(lab, f"{truth} (id {rec['id']!r})"))
        paths.append(manifest.parent / rec["path"])
    if len(by_id) != len(ids):
        extra = sorted(set(by_id) - set(ids))[:5]
        raise DataError(f"{truth}: {len(by_id) - len(ids)} frames are not in {manifest}, e.g. {extra}")
    import hashlib

    sha = hashlib.sha256(manifest.read_bytes() + truth.read_bytes()).hexdigest()
    images = _load_images(paths, ids, tuple(size), sha, manifest.parent.name, cache_dir)
    return Split(
        manifest.parent.name, ids, cities, images, np.asarray(cmds, np.int64), np.asarray(speeds, np.float32),
        np.asarray(regions, np.int64), np.stack(wps), sha,
    )


def _split(args, region_map: RegionMap, size) -> Split:
    if args.manifest:
        split = load_manifest(args.manifest, args.truth, region_map, size, args.cache or None)
    else:
        split = load_split(args.data, args.split, region_map, tuple(size), args.cache or None)
    if getattr(args, "region_source", "gps") == "city":
        split.region = city_only(split, region_map)
    return split


def city_only(split: Split, region_map: RegionMap) -> np.ndarray:
    """The split's region inputs as if the frames had no GPS: each frame's city-level id."""
    levels = region_map.city_levels()
    missing = sorted({c for c in split.cities if c not in levels})
    if missing:
        raise DataError(f"--region-source city: region map {region_map.source} has no city-level id for "
                        f"{', '.join(missing)} (built before anyd 0.2)")
    return np.asarray([levels[c] for c in split.cities], np.int64)


def evaluate_run(spec: str, args) -> tuple[str, dict, np.ndarray, Split]:
    name, _, rest = spec.partition("=")
    if not rest:
        raise ValueError(f"--run {spec!r}: expected NAME=RUN_DIR[@REGIONS_JSON]")
    run, _, map_path = rest.partition("@")
    from .engine import load_checkpoint, predict  # torch: only for PyTorch checkpoints

    model, ckpt = load_checkpoint(run)
    map_path = map_path or ckpt["args"]["regions"]
    region_map = RegionMap.load(map_path)
    region_map.check_vocabulary(ckpt["vocabulary"], f"run {run}")
    split = _split(args, region_map, ckpt["config"]["input_size"])
    pred = predict(model, split)
    return name, metrics.summary(pred, split.waypoints, split.command, split.cities), pred, split


def ensemble_members(spec: str, args) -> tuple[np.ndarray, Split]:
    """[M,N,3,5,2] member predictions on the split."""
    if spec.endswith(".toml"):
        import onnxruntime as ort

        path = Path(spec)
        members = tomllib.loads(path.read_text()).get("members")
        if not members:
            raise ValueError(f"{path}: no members")
        region_map = RegionMap.load(args.regions)
        preds, split = [], None
        for m in members:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 2
            sess = ort.InferenceSession(str(path.parent / m), opts, providers=["CPUExecutionProvider"])
            meta = sess.get_modelmeta().custom_metadata_map
            region_map.check_vocabulary(json.loads(meta["anyd.region_vocabulary"]), f"model {path.parent / m}")
            size = json.loads(meta["anyd.input_size"])
            if split is None:
                split = _split(args, region_map, size)
            out = []
            for s in range(0, len(split), 256):
                sl = slice(s, s + 256)
                feed = {
                    "image": split.images[sl].astype(np.float32) / 255.0,
                    "command": np.eye(3, dtype=np.float32)[split.command[sl]],
                    "speed": split.speed[sl],
                    "region": split.region[sl],
                }
                out.append(sess.run(["waypoints"], feed)[0])
            preds.append(np.concatenate(out))
        return np.stack(preds), split
    from .engine import load_checkpoint, predict

    preds, split = [], None
    for run in spec.split(","):
        model, ckpt = load_checkpoint(run)
        region_map = RegionMap.load(ckpt["args"]["regions"])
        region_map.check_vocabulary(ckpt["vocabulary"], f"run {run}")
        split = split or _split(args, region_map, ckpt["config"]["input_size"])
        preds.append(predict(model, split))
    return np.stack(preds), split


def confidence(members: np.ndarray, split: Split) -> dict:
    var, mean = metrics.ensemble_variance(members, split.command)
    err = metrics.ade(mean, metrics.commanded(split.waypoints, split.command))
    rc = metrics.risk_coverage(var, err)
    return {
        "members": int(members.shape[0]), "frames": int(len(err)),
        "spearman": metrics.spearman(var, err), "ade_all": float(err.mean()),
        "risk_coverage": rc, "ratio_at_50": rc[2]["ade"] / float(err.mean()),
        "ensemble": metrics.summary_commanded(mean, metrics.commanded(split.waypoints, split.command), split.command, split.cities),
    }


def format_table(results: dict[str, dict], split_name: str, n_frames: int) -> str:
    names = list(results)
    cities = sorted({c for r in results.values() for c in r["cities"]})
    w = max(12, *(len(n) for n in names))
    head = f"{'city':<6}" + "".join(f" | {n:^{w}}" for n in names)
    sub = f"{'':<6}" + "".join(f" | {'ADE':>{w // 2}} {'FDE':>{w - w // 2 - 1}}" for _ in names)
    lines = [f"ADE / FDE (m) on the {split_name} split ({n_frames} frames), commanded branch; Avg = mean of per-city numbers",
             head, sub, "-" * len(head)]
    for c in cities:
        lines.append(f"{c:<6}" + "".join(
            f" | {results[n]['cities'][c]['ade']:>{w // 2}.3f} {results[n]['cities'][c]['fde']:>{w - w // 2 - 1}.3f}" if c in results[n]["cities"] else f" | {'-':^{w}}"
            for n in names))
    lines.append("-" * len(head))
    lines.append(f"{'Avg':<6}" + "".join(f" | {results[n]['ade']:>{w // 2}.3f} {results[n]['fde']:>{w - w // 2 - 1}.3f}" for n in names))
    lines.append("")
    lines.append("Per command (balanced over cities)")
    lines.append(f"{'cmd':<8}" + "".join(f" | {n:^{w}}" for n in names))
    for k in COMMANDS:
        if all(k in results[n]["commands"] for n in names):
            lines.append(f"{k:<8}" + "".join(
                f" | {results[n]['commands'][k]['ade']:>{w // 2}.3f} {results[n]['commands'][k]['fde']:>{w - w // 2 - 1}.3f}" for n in names))
    return "\n".join(lines)


def format_confidence(conf: dict) -> str:
    lines = [f"Ensemble of {conf['members']}: variance vs ADE of the ensemble mean over {conf['frames']} frames: "
             f"Spearman {conf['spearman']:.3f}; ensemble balanced ADE {conf['ensemble']['ade']:.3f} FDE {conf['ensemble']['fde']:.3f}",
             "keep (lowest variance) | frames |   ADE  | ADE / ADE(all) | max variance (m²)"]
    for r in conf["risk_coverage"]:
        lines.append(f"{r['coverage'] * 100:>21.0f}% | {r['frames']:>6} | {r['ade']:.3f}  | {r['ade'] / conf['ade_all']:>14.3f} | {r['max_variance']:.4f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="benchmark directory (with --split)")
    p.add_argument("--split", default="test")
    p.add_argument("--manifest", help="instead of --data/--split: a manifest.jsonl of frames (e.g. the pool)")
    p.add_argument("--truth", help="with --manifest: their truth.jsonl")
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN_DIR[@REGIONS]")
    p.add_argument("--ensemble", help="ensemble.toml (ONNX, onnxruntime) or RUN,RUN,RUN")
    p.add_argument("--regions", default="data/regions.json", help="region map for the ONNX ensemble")
    p.add_argument("--cache", default=".anyd/cache")
    p.add_argument("--region-source", choices=("gps", "city"), default="gps",
                   help="gps: each frame's neighbourhood from its GPS (default); city: every frame as if it had no "
                        "GPS, conditioned on its city-level id (the cost of missing GPS)")
    p.add_argument("--json", help="also write all numbers here")
    args = p.parse_args(argv)
    if bool(args.manifest) != bool(args.truth):
        p.error("--manifest and --truth go together")
    if not (args.manifest or args.data):
        p.error("give --data (with --split) or --manifest with --truth")
    if args.run or (args.ensemble and not args.ensemble.endswith(".toml")):
        import torch

        torch.set_num_threads(2)
    try:
        results, report = {}, {"split": args.manifest or args.split, "region_source": args.region_source}
        n = 0
        for spec in args.run:
            name, summ, _, split = evaluate_run(spec, args)
            results[name] = summ
            n = len(split)
        if results:
            print(format_table(results, args.split, n))
            report["models"] = results
        if args.ensemble:
            members, split = ensemble_members(args.ensemble, args)
            conf = confidence(members, split)
            print()
            print(format_confidence(conf))
            report["confidence"] = conf
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(report, indent=2))
    except (DataError, RegionMapError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
