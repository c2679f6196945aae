"""Benchmark: peak memory of reading a ~200 MB COCO keypoints file (issue 15: 4.4 GB to
import, 10.1 GB to convert; the goal is at most 4× the file).

One generated file (default 1,031 images × 600 fruits, about 620,000 annotations and 208 MB
of JSON, written as our own exporter writes it), 1920×1080 images that are distinct files
(one JPEG with a different trailing byte count each, so registration hashes them apart).
Each measurement runs in a fresh process and reports its own peak RSS (``ru_maxrss``):

* ``python`` with dfpe's COCO reader imported, nothing read (the floor);
* ``json.loads`` of the file into plain dicts (what the reader did before);
* ``dfpe.formats.coco.iter_coco`` over every image (the reader now);
* ``dfpe convert FILE out --to yolo --images IMAGES``;
* ``dfpe import PROJECT --coco FILE --images IMAGES`` into a project holding the images.

    python -m bench.coco_memory                 # writes the "coco_memory" section of BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def write_coco(path: Path, n_images: int, per_image: int) -> int:
    """A COCO keypoints file of n_images × per_image fruits; returns the annotation count."""
    rnd = random.Random(0)
    cats = [{"id": 1, "name": "fruit_front", "supercategory": "dragon_fruit", "keypoints": ["stem", "navel"],
             "skeleton": [[1, 2]]},
            {"id": 2, "name": "fruit_back", "supercategory": "dragon_fruit", "keypoints": ["stem", "navel"],
             "skeleton": [[1, 2]]}]
    aid = 0
    with open(path, "w") as f:
        f.write('{"info": {"description": "bench"}, "licenses": [], "images": [')
        f.write(", ".join(json.dumps({"id": i + 1, "file_name": f"img{i:06d}.jpg", "width": 1920, "height": 1080})
                          for i in range(n_images)))
        f.write('], "annotations": [')
        for i in range(n_images):
            rows = []
            for j in range(per_image):
                aid += 1
                x, y = rnd.uniform(0, 1700), rnd.uniform(0, 900)
                w, h = rnd.uniform(40, 200), rnd.uniform(40, 170)
                rows.append(json.dumps({
                    "id": aid, "image_id": i + 1, "category_id": 1 + (j & 1), "bbox": [x, y, w, h], "area": w * h,
                    "iscrowd": 0, "keypoints": [x + 0.3 * w, y + 0.2 * h, 2, x + 0.7 * w, y + 0.8 * h, 1],
                    "num_keypoints": 2, "attributes": {"orientation": "back" if j & 1 else "front"}}))
            f.write(("" if i == 0 else ", ") + ", ".join(rows))
        f.write('], "categories": ' + json.dumps(cats) + "}\n")
    return aid


def write_images(folder: Path, n: int) -> None:
    import cv2
    import numpy as np

    folder.mkdir(parents=True)
    img = np.full((1080, 1920, 3), 90, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    data = buf.tobytes()
    for i in range(n):
        (folder / f"img{i:06d}.jpg").write_bytes(data + b"\0" * (i + 1))  # distinct bytes, same pixels


def _peak(code: str, *args: str) -> tuple[float, float]:
    """(peak RSS in MB, wall seconds) of ``python -c code args`` in a fresh process."""
    prog = code + "\nimport resource, sys\nprint('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", prog, *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{code[:60]}…: {r.stdout[-3000:]}\n{r.stderr[-2000:]}")
    kb = int(next(ln for ln in r.stdout.splitlines() if ln.startswith("PEAK")).split()[1])
    return kb / 1024, wall


FLOOR = "import dfpe.formats.coco, dfpe.formats.convert, dfpe.store"
JSON_LOADS = FLOOR + "\nimport json, sys\nd = json.loads(open(sys.argv[1], 'rb').read())\nassert d['annotations']"
READER = ("import sys\nfrom dfpe.formats.coco import iter_coco\n"
          "n = sum(len(a.fruits) for a, _ in iter_coco(sys.argv[1]))\nassert n > 0")
CONVERT = ("import sys\nfrom dfpe.cli import main\nsys.argv = ['dfpe', 'convert', sys.argv[1], sys.argv[2], "
           "'--to', 'yolo', '--images', sys.argv[3], '-q']\n"
           "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code")
IMPORT = ("import sys\nfrom dfpe.cli import main\nsys.argv = ['dfpe', 'import', sys.argv[2], '--coco', sys.argv[1], "
          "'--images', sys.argv[3], '--annotator', 'bench', '-q']\n"
          "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=1031)
    ap.add_argument("--per-image", type=int, default=600)
    ap.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md alone")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dfpe_coco_mem_"))
    try:
        coco = tmp / "big.json"
        n_ann = write_coco(coco, args.images, args.per_image)
        mb = coco.stat().st_size / 1e6
        write_images(tmp / "proj" / "images", args.images)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, "-m", "dfpe.cli", "init", str(tmp / "proj"), "--images",
                        str(tmp / "proj" / "images"), "-q"], check=True, env=env, capture_output=True)
        rows = []
        for name, code, extra in (
            ("python + dfpe's readers imported (the floor)", FLOOR, ()),
            ("`json.loads` into dicts (the reader before)", JSON_LOADS, (str(coco),)),
            ("`iter_coco`, every image", READER, (str(coco),)),
            ("`dfpe convert … --to yolo`", CONVERT, (str(coco), str(tmp / "yolo"), str(tmp / "proj" / "images"))),
            ("`dfpe import … --coco`", IMPORT, (str(coco), str(tmp / "proj"), str(tmp / "proj" / "images"))),
        ):
            peak, wall = _peak(code, *extra)
            rows.append((name, peak, wall))
            print(f"{name}: peak RSS {peak:,.0f} MB ({peak / mb:.2f}× the file), {wall:.1f} s", flush=True)
        floor = rows[0][1]
        lines = [
            f"A {mb:,.0f} MB COCO keypoints file: {args.images:,} images of 1920×1080, {n_ann:,} annotations "
            f"({args.per_image} per image). Peak RSS of a fresh process each (`ru_maxrss`); the goal is at most "
            f"4× the file.",
            "",
            "| step | peak RSS | × file | above the floor, × file | wall |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, peak, wall in rows:
            lines.append(f"| {name} | {peak:,.0f} MB | {peak / mb:.2f}× | {(peak - floor) / mb:.2f}× | {wall:.1f} s |")
        lines += ["", "`python -m bench.coco_memory` (`--images N --per-image K` for another size)."]
        text = "\n".join(lines)
        print(text)
        if not args.no_write:
            from bench.report import update_section

            update_section("coco_memory", "## COCO reading: peak memory\n\n" + text)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
