"""Benchmark of the shipped detector: size, cost, CPU latency, and accuracy on a held-out render set.

    python -m bench.model [--weights default] [--count 400] [--seed 20261212] [--renderer v1|v2] [--data DIR]

Renders the held-out set (a seed the default weights never saw) into a temporary folder
unless --data is given, evaluates with ``dfpe eval``'s code, and writes the section
"model" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from bench.report import update_section


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="default")
    ap.add_argument("--count", type=int, default=400)
    ap.add_argument("--seed", type=int, default=20261212)
    ap.add_argument("--renderer", default="v1", choices=("v1", "v2"), help="the held-out set's renderer")
    ap.add_argument("--data", type=Path, default=None, help="an existing held-out dfpe synth folder")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"),
                    help="prediction precision (fp32: the reference readings; auto is what dfpe predict uses)")
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    import torch

    from dfpe.model.evaluate import bars, evaluate_model
    from dfpe.model.info import TYPICAL_IMAGE, latency_ms, model_info, predict_latency_ms
    from dfpe.model.io import load_model, load_refiner
    from dfpe.model.predict import Predictor
    from dfpe.model.report import format_report
    from dfpe.model.sources import load_samples

    info = model_info(args.weights, 640, latency_runs=0)
    net, meta = load_model(args.weights)
    found = load_refiner(args.weights)
    refiner = found[0] if found else None
    infer = int(meta.get("infer_size", 640))
    band = meta.get("fruit_px")
    lat = {}
    for threads in (2, 1):
        torch.set_num_threads(threads)
        lat[threads] = latency_ms(net, 640, args.runs)
        if band:
            p = args.precision
            lat[f"{threads}@predict"] = predict_latency_ms(net, meta, (640, 640), args.runs, refiner=refiner, precision=p)
            if refiner is not None:
                lat[f"{threads}@detector"] = predict_latency_ms(net, meta, (640, 640), args.runs, precision=p)
                lat[f"{threads}@typical"] = predict_latency_ms(net, meta, (640, 640), args.runs, refiner=refiner, image_index=TYPICAL_IMAGE, precision=p)
        elif infer != 640:
            lat[f"{threads}@{infer}"] = latency_ms(net, infer, args.runs)
    torch.set_num_threads(2)

    tmp = None
    data = args.data
    if data is None:
        from dfpe.synth import write_dataset

        tmp = tempfile.TemporaryDirectory(prefix="dfpe_bench_model_")
        data = Path(tmp.name) / "heldout"
        write_dataset(data, args.count, seed=args.seed, size=(640, 640), progress=True, renderer=args.renderer)
    samples = [s for s, _ in load_samples(data)]
    t = time.perf_counter()
    report = evaluate_model(Predictor(args.weights, score_threshold=0.001, precision=args.precision), samples)
    eval_s = time.perf_counter() - t
    # The detector alone on the same images, in the same run: what the refiner adds.
    alone = evaluate_model(Predictor(args.weights, score_threshold=0.001, refine=False, precision=args.precision), samples) if refiner is not None else None
    print(format_report(report))
    from dfpe.model.plots import plot_errors_by_yaw, plot_history

    plots = Path(__file__).resolve().parent / "plots"
    plot_errors_by_yaw(report, plots / "model_errors_by_yaw.png")
    if meta.get("history"):
        plot_history(meta["history"], plots / "model_training.png")
    if found and found[1].get("history"):
        from dfpe.model.plots import plot_refiner_history

        plot_refiner_history(found[1]["history"], plots / "model_refiner_training.png")
    print(json.dumps({"latency_ms": lat, "eval_s": eval_s}, indent=1))

    hist = meta.get("history") or []
    wall_min = float(hist[-1]["elapsed_s"]) / 60 if hist else float("nan")
    scored = [h for h in hist if "score" in h]
    best_epoch = max(scored, key=lambda h: h["score"])["epoch"] if scored else "?"
    b, kt, kl, mt, a = report["box"], report["pose_tight"], report["pose_yolo_sigma"], report["matched"], report["angles"]
    rows = [
        "| metric | value |",
        "| --- | --- |",
        f"| parameters | {info['params']:,} ({info['params'] / 1e6:.2f} M; budget 2.65 M) |",
        f"| GFLOPs at 640×640 (FLOPs = 2 × MACs) | {info['gflops']:.2f} (budget 6.6) |",
        f"| CPU latency 640×640 batch 1, 2 threads | median {lat[2]['median']:.1f} ms, p95 {lat[2]['p95']:.1f} ms |",
        f"| CPU latency 640×640 batch 1, 1 thread | median {lat[1]['median']:.1f} ms, p95 {lat[1]['p95']:.1f} ms |",
        *(
            [
                f"| whole prediction of a 640×640 image (pyramid 640 + 320 + 160 px for fruits of {band[0]:g}–{band[1]:g} px, decoding and NMS included{', the refiner on every fruit' if refiner is not None else ''}), 2 threads | median {lat['2@predict']['median']:.1f} ms, p95 {lat['2@predict']['p95']:.1f} ms |",
                f"| the same, 1 thread | median {lat['1@predict']['median']:.1f} ms, p95 {lat['1@predict']['p95']:.1f} ms |",
            ]
            if band
            else [
                f"| CPU latency {infer}×{infer} batch 1 (the weights' inference size), 2 threads | median {lat[f'2@{infer}']['median']:.1f} ms, p95 {lat[f'2@{infer}']['p95']:.1f} ms |",
                f"| CPU latency {infer}×{infer} batch 1, 1 thread | median {lat[f'1@{infer}']['median']:.1f} ms, p95 {lat[f'1@{infer}']['p95']:.1f} ms |",
            ]
            if infer != 640
            else []
        ),
        "| YOLO11n-Pose (nc 2, kpt_shape [4,3]) same machine | measured side by side with ours in section \"yolo_baseline\" (`python -m bench.yolo_baseline`, in a venv that has ultralytics); the issue's figure: ~125 ms |",
    ]
    if refiner is not None:
        r = info["refiner"]
        rows[3:3] = [
            f"| pole refiner (second stage) | {r['params']:,} parameters (together {info['params'] + r['params']:,}, {(info['params'] + r['params']) / 1e6:.2f} M); "
            f"{r['gflops_per_fruit']:.3f} GFLOPs per fruit per reading, two readings (the crop and its mirror) |",
        ]
        rows += [
            f"| the whole prediction without the refiner (the detector alone), 2 threads | median {lat['2@detector']['median']:.1f} ms, p95 {lat['2@detector']['p95']:.1f} ms |",
            f"| the same, 1 thread | median {lat['1@detector']['median']:.1f} ms, p95 {lat['1@detector']['p95']:.1f} ms |",
            f"| (the latency image: render 5 of seed 20261212 at 640×640, 5 labelled fruits, {lat['2@predict']['fruits']} detections at conf ≥ 0.3) | |",
            f"| whole prediction with the refiner of a typical image (render 1: 2 labelled fruits, {lat['2@typical']['fruits']} detections at conf ≥ 0.3), 2 threads | median {lat['2@typical']['median']:.1f} ms, p95 {lat['2@typical']['p95']:.1f} ms |",
            f"| the same, 1 thread | median {lat['1@typical']['median']:.1f} ms, p95 {lat['1@typical']['p95']:.1f} ms |",
        ]
    acc = [
        "| held-out renders | P | R | mAP50 | mAP50-95 |",
        "| --- | --- | --- | --- | --- |",
        f"| boxes (B) | {b['P']:.3f} | {b['R']:.3f} | {b['mAP50']:.3f} | {b['mAP50-95']:.3f} |",
        f"| keypoints (P), σ = {report['oks']['sigma_tight']:g} (tight) | {kt['P']:.3f} | {kt['R']:.3f} | {kt['mAP50']:.3f} | {kt['mAP50-95']:.3f} |",
        f"| keypoints (P), σ = {report['oks']['sigma_yolo_default']:g} (YOLO-pose default) | {kl['P']:.3f} | {kl['R']:.3f} | {kl['mAP50']:.3f} | {kl['mAP50-95']:.3f} |",
    ]
    ang = [
        "| error (degrees) | mean | median | p95 | max |",
        "| --- | --- | --- | --- | --- |",
    ]
    for k, name in (("roll_deg", "roll"), ("yaw_deg", "yaw (signed)"), ("abs_yaw_deg", "abs(yaw)")):
        e = a[k]
        ang.append(f"| {name} | {e['mean']:.2f} | {e['median']:.2f} | {e['p95']:.2f} | {e['max']:.2f} |")
    binned = ["| true abs(yaw) | fruits | orientation accuracy | roll median | roll p95 | yaw median | yaw p95 |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in a["by_true_yaw"]:
        lo, hi = row["true_abs_yaw_deg"]
        binned.append(
            f"| {lo:.0f}–{hi:.0f}° | {row['count']} | {100 * row['orientation_accuracy']:.1f} % | {row['roll']['median']:.2f} | {row['roll']['p95']:.2f} | {row['yaw']['median']:.2f} | {row['yaw']['p95']:.2f} |"
        )
    compare: list[str] = []
    if alone is not None:
        compare = [
            "Side by side on the same images, in the same run — the detector alone (`dfpe eval --no-refine`) and with the pole refiner:",
            "",
            "| | keypoint mAP50 tight | keypoint mAP50-95 tight | box mAP50 | orientation | mean IoU | stem error median / p95 | navel error median / p95 | roll median / p95 | yaw median / p95 |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for name, rep in (("detector alone", alone), ("detector + refiner", report)):
            m_, a_ = rep["matched"], rep["angles"]
            compare.append(
                f"| {name} | {rep['pose_tight']['mAP50']:.3f} | {rep['pose_tight']['mAP50-95']:.3f} | {rep['box']['mAP50']:.3f} | "
                f"{100 * m_['orientation_accuracy']:.2f} % | {m_['mean_iou']:.3f} | "
                f"{m_['stem_error_frac_diag']['median']:.4f} / {m_['stem_error_frac_diag']['p95']:.4f} | "
                f"{m_['navel_error_frac_diag']['median']:.4f} / {m_['navel_error_frac_diag']['p95']:.4f} | "
                f"{a_['roll_deg']['median']:.2f}° / {a_['roll_deg']['p95']:.2f}° | {a_['yaw_deg']['median']:.2f}° / {a_['yaw_deg']['p95']:.2f}° |"
            )
        compare.append("")
    bar_rows = ["| bar | measured | goal | |", "| --- | --- | --- | --- |"]
    for name, v, c, goal, ok in bars(report):
        bar_rows.append(f"| {name} | {v:.3f} | {c} {goal:g} | {'met' if ok else '**missed**'} |")
    text = "\n".join(
        [
            "## model",
            "",
            f"Shipped weights `{info['model'].split('/dfpe/')[-1]}` ({Path(info['model']).stat().st_size / 1e6:.1f} MB). "
            f"Held-out set: {len(samples)} renders `dfpe synth --seed {args.seed} --size 640x640 --renderer {args.renderer}` "
            f"({report['fruits']} labelled fruits), never seen in training. Evaluation "
            + (f"over the weights' image pyramid (fruits of {band[0]:g}–{band[1]:g} px per level)" if band else f"at the weights' inference size ({infer} px long side)")
            + ", all detections for mAP "
            f"(pycocotools-exact, max 100 boxes / 20 keypoint sets per image), conf ≥ {mt['conf']:g} for the per-fruit errors; "
            "front/back are the two classes. OKS area = box w·h. Roll and yaw are `estimate_pose` on the predicted box and "
            "keypoints with each fruit's true m, against the rendered truth.",
            "",
            *rows,
            "",
            *acc,
            "",
            f"Matched fruits: {mt['matched']}/{report['fruits']} (recall {100 * mt['recall']:.1f} %), mean IoU {mt['mean_iou']:.3f}, "
            f"orientation accuracy {100 * mt['orientation_accuracy']:.2f} %, visibility accuracy {100 * mt['visibility_accuracy']:.1f} %; "
            f"stem error median {mt['stem_error_frac_diag']['median']:.4f} / p95 {mt['stem_error_frac_diag']['p95']:.4f}, "
            f"navel median {mt['navel_error_frac_diag']['median']:.4f} / p95 {mt['navel_error_frac_diag']['p95']:.4f} of the box diagonal.",
            "",
            *ang,
            "",
            *binned,
            "",
            "![roll and yaw errors by true yaw](bench/plots/model_errors_by_yaw.png)",
            "",
            "![training curves of the shipped weights](bench/plots/model_training.png)",
            "",
            *compare,
            *bar_rows,
            "",
            f"Training: `{meta.get('command', '?')}` — these weights are the checkpoint of epoch {best_epoch} (best validation "
            f"score), saved {wall_min:.1f} min into the run on this machine's CPU.",
            *(
                [
                    "",
                    f"Refiner: `{found[1].get('command', '?')}` — {found[1]['history'][-1]['elapsed_s'] / 60:.1f} min of training "
                    f"on {found[1].get('train_fruits', '?')} fruit crops; its training curves:",
                    "",
                    "![refiner training curves](bench/plots/model_refiner_training.png)",
                ]
                if found and found[1].get("history")
                else []
            ),
            "",
            f"Reproduce: `python -m bench.model --weights {args.weights} --count {args.count} --seed {args.seed} --renderer {args.renderer} --precision {args.precision}` "
            f"(evaluation took {eval_s:.0f} s). Prediction ran in {args.precision}; `dfpe predict`'s default, `auto`, is bf16 on a CPU "
            "with native bfloat16 (as here) and fp32 elsewhere (section \"yolo_baseline\" times both).",
        ]
    )
    if not args.no_report:
        update_section("model", text)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
