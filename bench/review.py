"""The agreement report over a 100,000-image project with a second pass on 10 % of it.

Run: python -m bench.review [--images 100000] [--fraction 0.1]
Goal (issue 7): ``agreement_summary`` + ``write_report`` (what ``dfpe review-report`` does)
under 10 s. The project is generated once into bench/out/review/ (2 fruits per image by
"alice"; the store selects the second-pass sample; "bob" labels those images again with
realistic noise), then every measured step runs in a fresh subprocess so that its peak
memory (ru_maxrss) is its own.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import typer

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "review"
W, H = 1920, 1080


def _fruits(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """n exact spheroid silhouettes (box, stem, navel, orientation, visibility)."""
    m = 1.4
    big_a = rng.uniform(120, 300, n) / 2
    big_b = big_a / m
    phi = rng.uniform(-np.pi, np.pi, n)
    psi = np.radians(rng.uniform(-80, 80, n))
    d = np.stack([np.cos(psi) * np.cos(phi), np.cos(psi) * np.sin(phi), -np.sin(psi)], axis=1)
    hw = np.sqrt(big_b**2 + (big_a**2 - big_b**2) * d[:, 0] ** 2)
    hh = np.sqrt(big_b**2 + (big_a**2 - big_b**2) * d[:, 1] ** 2)
    c = np.stack([rng.uniform(300, W - 300, n), rng.uniform(250, H - 250, n)], axis=1)
    return {
        "box": np.stack([c[:, 0] - hw, c[:, 1] - hh, c[:, 0] + hw, c[:, 1] + hh], axis=1),
        "stem": c - big_a[:, None] * d[:, :2],
        "navel": c + big_a[:, None] * d[:, :2],
        "front": psi > 0,
        "stem_vis": rng.random(n) > 0.10,
        "navel_vis": rng.random(n) > 0.15,
    }


def _noisy(rng: np.random.Generator, f: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A second annotator: ±2 px jitter, 3 % orientation flips, 5 % visibility flips."""
    n = len(f["front"])
    box = f["box"] + rng.normal(0, 2.0, (n, 4))
    box[:, 2] = np.maximum(box[:, 2], box[:, 0] + 4)
    box[:, 3] = np.maximum(box[:, 3], box[:, 1] + 4)
    return {
        "box": box,
        "stem": np.clip(f["stem"] + rng.normal(0, 2.0, (n, 2)), box[:, :2], box[:, 2:]),
        "navel": np.clip(f["navel"] + rng.normal(0, 2.0, (n, 2)), box[:, :2], box[:, 2:]),
        "front": f["front"] ^ (rng.random(n) < 0.03),
        "stem_vis": f["stem_vis"] ^ (rng.random(n) < 0.05),
        "navel_vis": f["navel_vis"] ^ (rng.random(n) < 0.05),
    }


def _payload(f: dict[str, np.ndarray], idx: np.ndarray) -> str:
    """The store's payload JSON (dfpe.schema.Fruit, exclude_none) for the fruits ``idx``."""
    out = []
    for i in idx:
        b = f["box"][i]
        out.append({
            "box": {"x1": float(b[0]), "y1": float(b[1]), "x2": float(b[2]), "y2": float(b[3])},
            "orientation": "front" if f["front"][i] else "back",
            "stem": {"x": float(f["stem"][i, 0]), "y": float(f["stem"][i, 1]), "visible": bool(f["stem_vis"][i])},
            "navel": {"x": float(f["navel"][i, 0]), "y": float(f["navel"][i, 1]), "visible": bool(f["navel_vis"][i])},
            "provenance": "manual",
        })
    return json.dumps(out, separators=(",", ":"))


def generate(path: Path, images: int, fraction: float, seed: int = 0) -> dict[str, int]:
    """The benchmark project: ``images`` images × 2 fruits by alice, bob on the sample."""
    from dfpe.schema import ProjectSettings
    from dfpe.store import NewImage, Project
    from dfpe.store.revisions import insert_revision
    from dfpe.store.state import refresh

    if path.exists():
        import shutil

        shutil.rmtree(path)
    rng = np.random.default_rng(seed)
    p = Project.init(path, settings=ProjectSettings(second_pass_fraction=fraction, second_pass_seed=seed), progress=False)
    p.register_images(NewImage(f"images/{i // 1000:03d}/img_{i:06d}.jpg", W, H, f"{i:064x}", f"{i // 1000:03d}")
                      for i in range(images))
    ids = [r[0] for r in p.db.conn.execute("SELECT id FROM images ORDER BY id")]
    selected = {r[0] for r in p.db.conn.execute("SELECT id FROM images WHERE second_pass = 1")}
    a = _fruits(rng, 2 * images)
    b = _noisy(rng, a)
    drop = rng.random(2 * images) < 0.02  # bob misses 2 % of fruits
    # bob has done 80 % of his second pass so far: the rest is still awaiting it
    sample = len(selected)
    selected = {i for i in sorted(selected) if rng.random() < 0.8}
    with p.db.write() as conn:
        for k, image_id in enumerate(ids):
            idx = np.array([2 * k, 2 * k + 1])
            insert_revision(conn, image_id, "alice", _payload(a, idx), 2, None, "manual", None, None, "save")
            if image_id in selected:
                keep = idx[~drop[idx]]
                insert_revision(conn, image_id, "bob", _payload(b, keep), len(keep), None, "manual", None, None, "save")
        refresh(conn, ids)
    n = {"images": images, "fruits": 2 * images, "second_pass": sample, "bob": len(selected)}
    p.close()
    (path / "bench_info.json").write_text(json.dumps(n))
    return n


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(step: str, path: Path) -> None:
    """One step in this (fresh) process; prints a JSON line with time and peak memory."""
    from dfpe.review.report import write_report
    from dfpe.review.summary import agreement_summary
    from dfpe.review.workflow import blind_compare_all
    from dfpe.store import Project
    from dfpe.store import review_queries as rq

    base = _rss_mb()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    cpu0 = ru0.ru_utime + ru0.ru_stime
    p = Project.open(path)
    t0 = time.perf_counter()
    info: dict[str, object] = {}
    if step == "compare":
        outs = blind_compare_all(p)
        info = {"images": len(outs), "disputes": sum(len(o.dispute_ids) for o in outs)}
    elif step == "report":
        s = agreement_summary(p)
        t_sum = time.perf_counter() - t0
        files = write_report(s, OUT / "report", rq.awaiting_paths(p))
        info = {"summary_s": round(t_sum, 3), "files": len(files),
                "pairs": [(x.label, x.matched, x.kappa_orientation, x.kappa_visibility) for x in s.pairs],
                "dyaw_by_yaw": {k: v["median"] for k, v in s.pairs[0].dyaw_by_yaw.items()} if s.pairs else {},
                "open_disputes": s.disputes["open"], "awaiting": s.awaiting_second_pass}
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    p.close()
    print(json.dumps({"step": step, "wall_s": round(wall, 3), "peak_rss_mb": round(_rss_mb(), 1),
                      "cpu_s": round(ru.ru_utime + ru.ru_stime - cpu0, 3),
                      "rss_before_mb": round(base, 1), **info}))


def _run(step: str, path: Path) -> dict:
    res = subprocess.run([sys.executable, "-m", "bench.review", "--step", step, "--path", str(path)],
                         cwd=ROOT, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"bench step {step} failed:\n{res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _measure_source(path: Path) -> dict:
    before = _run("report", path)  # before any blind comparison of this run
    compare = _run("compare", path)
    report = _run("report", path)
    t1 = time.perf_counter()
    ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cli = subprocess.run([str(Path(sys.executable).with_name("dfpe")), "review-report", str(path), "--out", str(OUT / "report_cli")],
                         cwd=ROOT, capture_output=True, text=True, check=False)
    cli_s = time.perf_counter() - t1
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if cli.returncode != 0:
        raise SystemExit(f"dfpe review-report failed:\n{cli.stderr}")
    cli_cpu = (ch1.ru_utime + ch1.ru_stime) - (ch0.ru_utime + ch0.ru_stime)
    return {"before": before, "compare": compare, "report": report, "cli_s": cli_s, "cli_cpu_s": cli_cpu,
            "cli_rss_mb": ch1.ru_maxrss / 1024}


def _table(r: dict) -> str:
    b, c, rep = r["before"], r["compare"], r["report"]
    pairs = "; ".join(f"{lab}: {m:,} fruit pairs, κ orientation {ko:.3f}, κ visibility {kv:.3f}" for lab, m, ko, kv in rep["pairs"])
    return f"""| step | wall time | CPU time | peak RSS |
| --- | --- | --- | --- |
| agreement report (`agreement_summary` + `write_report`), before the comparison | {b['wall_s']:.2f} s (summary {b['summary_s']:.2f} s) | {b['cpu_s']:.2f} s | {b['peak_rss_mb']:.0f} MB |
| blind comparison of every double-annotated image (`dfpe review-compare`), opening disputes | {c['wall_s']:.2f} s for {c['images']:,} images, {c['disputes']:,} disputes | {c['cpu_s']:.2f} s | {c['peak_rss_mb']:.0f} MB |
| agreement report after it (`agreement_summary` + `write_report`) | **{rep['wall_s']:.2f} s** (summary {rep['summary_s']:.2f} s) | {rep['cpu_s']:.2f} s | {rep['peak_rss_mb']:.0f} MB |
| the whole command `dfpe review-report PROJECT --out DIR` (interpreter start and imports included) | **{r['cli_s']:.2f} s** | {r['cli_cpu_s']:.2f} s | {r['cli_rss_mb']:.0f} MB (max over child processes) |

{pairs}; {rep['open_disputes']:,} open disputes; {rep['awaiting']:,} images awaiting a second pass.
Median |Δyaw| by |yaw| of A: {', '.join(f"{k}°: {'n/a' if v is None else f'{v:.1f}°'}" for k, v in rep['dyaw_by_yaw'].items())}."""


def main(
    images: int = typer.Option(100_000, help="Images in each generated project."),
    fraction: float = typer.Option(0.1, help="Second-pass fraction (realistic project)."),
    step: str = typer.Option("", help="Internal: run one measured step."),
    path: Path = typer.Option(OUT / "project", help="Internal: the project of --step."),
    write: bool = typer.Option(True, help="Write the section of BENCHMARKS.md (--no-write for trial runs)."),
) -> None:
    if step:
        measure(step, path)
        return
    from bench.store import step_generate

    t0 = time.perf_counter()
    store_info = step_generate(OUT / "store", images)  # the store benchmark's own project
    store_gen = time.perf_counter() - t0
    store = _measure_source(OUT / "store" / "project")
    t0 = time.perf_counter()
    n = generate(OUT / "project", images, fraction)
    noisy_gen = time.perf_counter() - t0
    noisy = _measure_source(OUT / "project")
    worst = max(store["report"]["wall_s"], store["cli_s"], noisy["report"]["wall_s"], noisy["cli_s"])
    goal = "met" if worst < 10 else "MISSED"
    md = f"""## review — agreement report

`python -m bench.review --images {images} --fraction {fraction}`

Goal (issue 7): the agreement report over the 100,000-image project with a second pass on
10 % of it under 10 s — **{goal}** (slowest measurement below: {worst:.2f} s). Each step runs
in a fresh process; peak RSS includes the interpreter and imports. Project generation is
not measured. The machine (2 cores) was shared with other jobs while this ran, so wall
times vary a lot between runs; the CPU time (user + system) of each step is steadier.

**1. The store benchmark's project** (`bench.store.step_generate`, generated in {store_gen:.0f} s):
{store_info['images']:,} images, {store_info['fruits']:,} fruits in heads; alice labels 90 %
of the images, bob 10 % of all of them (blind second pass); 1,500 disputes written by the
store benchmark (1,000 open). Its fruits are a fixed pattern, not real disagreement, so its κ
values mean nothing; it measures scale.

{_table(store)}

**2. A realistic second pass** (`bench.review.generate`, {noisy_gen:.0f} s): {images:,} images ×
2 exact spheroid fruits by alice; the store's reproducible sample selected {n['second_pass']:,}
({fraction:.0%}) for a second pass; bob has labelled {n['bob']:,} of them (80 %) again blind with
±2 px jitter, 3 % orientation flips, 5 % visibility flips and 2 % missed fruits; the rest
still awaits the second pass.

{_table(noisy)}
"""
    if write:
        from bench.report import update_section

        update_section("review", md)
    print(md)


if __name__ == "__main__":
    typer.run(main)
