"""Our detector next to YOLO11n-Pose (the paper's model) on the same CPU, in one process.

    python -m bench.yolo_baseline [--weights default] [--runs 40]

Needs ``ultralytics`` importable beside this project, which the project's own venv does not
hold (ultralytics needs torchvision, and no torchvision wheel imports beside this machine's
CPU torch 2.13.0). A separate venv does it; the torch it brings runs both models here:

    python3.11 -m venv /tmp/yolo-venv
    /tmp/yolo-venv/bin/pip install torch==2.14.1 torchvision==0.29.1 ultralytics==8.4.190
    /tmp/yolo-venv/bin/pip install -e .
    /tmp/yolo-venv/bin/python -m bench.yolo_baseline

YOLO11n-Pose is built from Ultralytics' own ``yolo11n-pose.yaml`` with our layout (nc = 2
for front/back, kpt_shape [4, 3]); no weights are downloaded, since speed does not depend on
them. Both models see the same rendered 640×640 image, timed in alternation (A, B, A, B …)
so that the shared machine's load falls on both alike. Writes the section
"yolo_baseline" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import copy
import json
import os

import numpy as np

from bench.report import update_section
from bench.timing import alternate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="default")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    os.environ.setdefault("YOLO_OFFLINE", "1")  # never reach for a hub: this machine has none
    import torch
    import ultralytics
    from ultralytics import YOLO

    from dfpe.model.info import BUSY_IMAGE, TYPICAL_IMAGE, probe_image
    from dfpe.model.io import load_model, load_refiner
    from dfpe.model.network import count_flops, count_params
    from dfpe.model.predict import Predictor

    yolo = YOLO("yolo11n-pose.yaml", task="pose")
    from ultralytics.nn.tasks import PoseModel

    yolo.model = PoseModel("yolo11n-pose.yaml", nc=2, data_kpt_shape=(4, 3), verbose=False)
    yolo.model.names = {0: "front", 1: "back"}
    ynet = yolo.model.eval()
    # Its predict() fuses each convolution with its batch norm; time the network the same way.
    yfused = copy.deepcopy(ynet).fuse(verbose=False).eval()
    net, meta = load_model(args.weights)
    found = load_refiner(args.weights)
    refiner = found[0] if found else None
    ours = Predictor(net.cpu(), device="cpu", fruit_px=meta.get("fruit_px"), refiner=refiner, precision="fp32")
    ours_alone = Predictor(net.cpu(), device="cpu", fruit_px=meta.get("fruit_px"), precision="fp32")
    ours_bf16 = Predictor(net.cpu(), device="cpu", fruit_px=meta.get("fruit_px"), refiner=refiner, precision="bf16")

    sizes = {
        "yolo": {"params": count_params(ynet), "gflops": count_flops(ynet) / 1e9},
        "ours": {
            "params": count_params(net) + (count_params(refiner) if refiner else 0),
            "gflops": count_flops(net) / 1e9,
        },
    }
    rows: dict[str, dict[str, dict[str, float]]] = {}
    x = torch.rand(1, 3, 640, 640)
    for threads in (2, 1):
        torch.set_num_threads(threads)
        with torch.inference_mode():
            rows[f"{threads}@network"] = alternate({"yolo": lambda: yfused(x), "ours": lambda: net(x)}, args.runs)
        for label, index in (("busy", BUSY_IMAGE), ("typical", TYPICAL_IMAGE)):
            img = probe_image((640, 640), index)
            bgr = np.ascontiguousarray(img[..., ::-1])  # Ultralytics reads numpy images as BGR
            fns = {
                "yolo": lambda bgr=bgr: yolo.predict(bgr, imgsz=640, device="cpu", verbose=False),
                "ours": lambda img=img: ours.predict([img]),
                "ours_alone": lambda img=img: ours_alone.predict([img]),
                "ours_bf16": lambda img=img: ours_bf16.predict([img]),
            }
            rows[f"{threads}@{label}"] = alternate(fns, args.runs)
    torch.set_num_threads(2)
    out = {
        "versions": {
            "torch": torch.__version__,
            "ultralytics": ultralytics.__version__,
        },
        "sizes": sizes,
        "latency_ms": rows,
    }
    print(json.dumps(out, indent=1))
    if args.no_report:
        return

    def cell(r: dict[str, float]) -> str:
        return f"{r['median']:.1f} / {r['p95']:.1f}"

    def ratio(a: dict[str, float], b: dict[str, float]) -> str:
        return f"{a['median'] / b['median']:.2f}×"

    lines = [
        "## yolo_baseline — our model next to YOLO11n-Pose, same machine, same process",
        "",
        (
            f"`python -m bench.yolo_baseline --runs {args.runs}` in a venv with torch {torch.__version__} and "
            f"ultralytics {ultralytics.__version__} (install lines in the script's docstring). YOLO11n-Pose is "
            "Ultralytics' `yolo11n-pose.yaml` with nc = 2 and kpt_shape [4, 3], untrained (speed does not "
            "depend on the weights); ours is the shipped `default` weights. Each row times the two in "
            "alternation on the same rendered 640×640 image, batch 1, CPU. Milliseconds, median / p95."
        ),
        "",
        "| | YOLO11n-Pose | ours (detector + refiner) | ours ÷ YOLO (medians) | ours, detector alone | ours in bf16 (`--precision bf16`) | ours in bf16 ÷ YOLO |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        f"| parameters | {sizes['yolo']['params']:,} | {sizes['ours']['params']:,} | | {count_params(net):,} | | |",
        (
            f"| GFLOPs at 640×640 (network; same counter for both) | {sizes['yolo']['gflops']:.2f} | "
            f"{sizes['ours']['gflops']:.2f} + 0.09 per fruit per refiner reading | | {sizes['ours']['gflops']:.2f} | | |"
        ),
    ]
    for threads in (2, 1):
        t = "2 threads" if threads == 2 else "1 thread"
        n = rows[f"{threads}@network"]
        lines.append(
            f"| network forward pass (fp32; YOLO's fused as its predict runs it), {t} | {cell(n['yolo'])} | — | "
            f"{ratio(n['ours'], n['yolo'])} (detector alone) | {cell(n['ours'])} | | |"
        )
        for label in ("typical", "busy"):
            r = rows[f"{threads}@{label}"]
            what = "render 1, two fruits" if label == "typical" else "render 5, a busy image"
            lines.append(
                f"| whole prediction ({what}: YOLO's `predict`, our `Predictor.predict`), {t} | "
                f"{cell(r['yolo'])} | {cell(r['ours'])} | {ratio(r['ours'], r['yolo'])} | {cell(r['ours_alone'])} | "
                f"{cell(r['ours_bf16'])} | {ratio(r['ours_bf16'], r['yolo'])} |"
            )
    lines += [
        "",
        (
            "Whole prediction: for YOLO, its letterbox, forward pass and NMS at 640; for ours, the "
            "letterbox, every pyramid level the weights use (640 + 320 + 160 px), decoding, NMS and "
            'the refiner on every fruit found. The issue\'s goal is "no slower" than YOLO11n-Pose: a ratio '
            "of at most 1. YOLO runs in float32: its predict offers half precision on CUDA only."
        ),
    ]
    update_section("yolo_baseline", "\n".join(lines))


if __name__ == "__main__":
    main()
