"""CPU cost of the two backbones, measured side by side in one run (AnyD model, batch of 32).

    python -m anyd_train.backbone_speed --threads 1 --repeats 10

For each backbone: parameters, ONNX file size, the median time of an inference batch (eval, no
grad) and of a training step (forward + backward + SGD step), and the ratio to the small CNN.
The two models alternate within every repeat, so machine load hits both alike.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

from .export import INPUTS, OPSET, OnnxInterface, example_inputs
from .model import BACKBONES, ModelConfig, build_model, count_parameters


def onnx_bytes(model) -> int:
    ex = example_inputs(2, tuple(model.cfg.input_size), model.cfg.n_regions, seed=0)
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        path = Path(d) / "m.onnx"
        torch.onnx.export(OnnxInterface(model).eval(), tuple(torch.from_numpy(ex[k]) for k in INPUTS), str(path), dynamo=False,
                          opset_version=OPSET, input_names=list(INPUTS), output_names=["waypoints"],
                          dynamic_axes={k: {0: "batch"} for k in (*INPUTS, "waypoints")})
        return path.stat().st_size


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anyd_train.backbone_speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--input-size", type=int, nargs=2, default=(48, 80), metavar=("H", "W"))
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    size = tuple(args.input_size)
    models = {b: build_model(ModelConfig(kind="anyd", n_regions=33, input_size=size, backbone=b)) for b in BACKBONES}
    opts = {b: torch.optim.SGD(m.parameters(), lr=1e-3, momentum=0.9) for b, m in models.items()}
    image, speed = torch.rand(args.batch, 3, *size), torch.rand(args.batch) * 20
    region = torch.randint(0, 33, (args.batch,))
    infer: dict[str, list[float]] = {b: [] for b in models}
    step: dict[str, list[float]] = {b: [] for b in models}
    for r in range(args.repeats + 1):  # the first round warms up and is not counted
        for b, m in models.items():
            m.eval()
            t = time.perf_counter()
            with torch.no_grad():
                m(image, speed, region)
            ti = time.perf_counter() - t
            m.train()
            t = time.perf_counter()
            loss = m(image, speed, region).waypoints.abs().mean()
            opts[b].zero_grad()
            loss.backward()
            opts[b].step()
            ts = time.perf_counter() - t
            if r:
                infer[b].append(ti)
                step[b].append(ts)
    base = BACKBONES[0]
    mi, ms = {b: statistics.median(v) for b, v in infer.items()}, {b: statistics.median(v) for b, v in step.items()}
    print(f"AnyD, batch {args.batch}, input {size[0]}x{size[1]}, {args.threads} thread(s), median of {args.repeats}")
    print(f"{'backbone':<14}|{'params':>10} |{'ONNX MB':>8} |{'infer ms':>9} |{'× ' + base:>13} |{'train-step ms':>14} |{'× ' + base:>13}")
    for b, m in models.items():
        print(f"{b:<14}|{count_parameters(m):>10} |{onnx_bytes(m) / 1e6:>8.2f} |{mi[b] * 1e3:>9.1f} |{mi[b] / mi[base]:>13.2f} |"
              f"{ms[b] * 1e3:>14.1f} |{ms[b] / ms[base]:>13.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
