"""A user's YOLO-pose ONNX through ``dfpe.model.yolo.YoloPose`` next to Ultralytics' own
predict of the same ONNX and of its ``.pt``, on one CPU, in one process.

    python -m bench.yolo_pose [--runs 40]

Runs in the Ultralytics venv of ``scripts/make_yolo_fixture`` (it needs ultralytics, which
needs torchvision, which does not import beside the project's CPU torch), with this repo on
PYTHONPATH and pydantic installed there:

    PYTHONPATH=$PWD /tmp/yolo-venv/bin/python -m bench.yolo_pose

Two models: YOLO11n-Pose from Ultralytics' ``yolo11n-pose.yaml`` (nc 2, kpt_shape [4, 3],
untrained: speed does not depend on the weights) exported at 640, at the default
``conf`` 0.25; and the trained narrow fixture model (tests/fixtures/yolo, imgsz 320) at
``conf`` 0.05, where it finds fruits, so NMS and decoding have work. The same rendered
640×640 image, batch 1, timed in alternation. Writes the section "yolo_pose" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from bench.report import update_section
from bench.timing import alternate

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "yolo"


def _yolo11n_pose(work: Path) -> tuple[Path, Path]:
    """(.pt, .onnx) of an untrained YOLO11n-Pose with our layout."""
    import ultralytics
    from ultralytics import YOLO

    text = (Path(ultralytics.__file__).parent / "cfg/models/11/yolo11-pose.yaml").read_text()
    cfg = work / "yolo11n-pose.yaml"  # "yolo11n" in the name picks the n scale
    cfg.write_text(text.replace("nc: 80", "nc: 2").replace("kpt_shape: [17, 3]", "kpt_shape: [4, 3]"))
    model = YOLO(str(cfg), task="pose")
    model.model.names = {0: "fruit_front", 1: "fruit_back"}
    pt = work / "yolo11n-pose-dfpe.pt"
    model.save(str(pt))
    onnx = Path(YOLO(str(pt)).export(format="onnx", imgsz=640, dynamic=False, simplify=True, opset=17, device="cpu"))
    return pt, onnx


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("YOLO_OFFLINE", "1")
    import torch
    import ultralytics
    from ultralytics import YOLO

    from dfpe.model.info import TYPICAL_IMAGE, probe_image
    from dfpe.model.yolo import YoloPose

    torch.set_num_threads(2)
    rgb = probe_image((640, 640), TYPICAL_IMAGE)
    bgr = rgb[..., ::-1].copy()
    rows = []
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        pt, onnx = _yolo11n_pose(Path(tmp))
        cases = [("YOLO11n-Pose (untrained), imgsz 640, conf 0.25", pt, onnx, 640, 0.25),
                 ("fixture model (narrow, trained), imgsz 320, conf 0.05", FIXTURE / "dfpe_pose.pt",
                  FIXTURE / "dfpe_pose.onnx", 320, 0.05)]
        for label, pt_path, onnx_path, size, conf in cases:
            ours = YoloPose(onnx_path, score_threshold=conf, device="cpu")
            u_onnx = YOLO(str(onnx_path), task="pose")
            u_pt = YOLO(str(pt_path))
            n = len(ours.predict([rgb])[0])
            n_u = len(u_onnx.predict(bgr, conf=conf, imgsz=size, device="cpu", verbose=False)[0])
            t = alternate({
                "ours": lambda: ours.predict([rgb]),
                "u_onnx": lambda: u_onnx.predict(bgr, conf=conf, imgsz=size, device="cpu", verbose=False),
                "u_pt": lambda: u_pt.predict(bgr, conf=conf, imgsz=size, device="cpu", verbose=False),
            }, args.runs)
            rows.append((label, n, n_u, t))
    load = (load0 + os.getloadavg()[0]) / 2
    if args.no_report:
        print(rows)
        return

    def cell(d: dict[str, float]) -> str:
        return f"{d['median']:.1f} / {d['p95']:.1f}"

    lines = [
        "## yolo_pose — a user's YOLO-pose ONNX: `YoloPose` next to Ultralytics' own predict",
        "",
        f"`PYTHONPATH=$PWD /tmp/yolo-venv/bin/python -m bench.yolo_pose --runs {args.runs}` (the venv of "
        f"`scripts/make_yolo_fixture`: torch {torch.__version__}, ultralytics {ultralytics.__version__}). "
        "One rendered 640×640 image, batch 1, CPU, 2 threads, the three timed in alternation. Milliseconds, "
        "median / p95, for a whole prediction (letterbox, forward pass, NMS, scaling back; ours also "
        "decodes Algorithm 1 into Detections). Both ONNX runs use onnxruntime. The machine is shared: "
        f"its 1-minute load average was {load:.1f} while this ran (2 cores), so compare within a row.",
        "",
        "| model | fruits (ours / Ultralytics) | `YoloPose` (.onnx, onnxruntime) | Ultralytics predict, .onnx | "
        "Ultralytics predict, .pt (torch) | ours ÷ Ultralytics .onnx |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for label, n, n_u, t in rows:
        lines.append(f"| {label} | {n} / {n_u} | {cell(t['ours'])} | {cell(t['u_onnx'])} | {cell(t['u_pt'])} | "
                     f"{t['ours']['median'] / t['u_onnx']['median']:.2f}× |")
    print(update_section("yolo_pose", "\n".join(lines)))


if __name__ == "__main__":
    main()
