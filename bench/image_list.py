"""The app's image list at 100,000 images: one page (8 rows) per sort and filter.

Run: python -m bench.image_list [--images 100000]
A project of registered images (no files: ``register_images``), a fifth of them labelled by
alice (0–6 fruits each, one write transaction), 1 % flagged; then each page query of the
Image list panel (``Project.list_images``) at offset 0 and in the middle, best of 5 runs.
Goal (issue 16, item 14): a page in well under a second whatever the sort.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def build(root: Path, n: int):
    from dfpe.store import NewImage, Project
    from dfpe.store.base import now
    from dfpe.store.revisions import insert_revision
    from dfpe.store.state import refresh

    p = Project.init(root, progress=False)
    p.register_images(NewImage(f"images/{i // 1000:03d}/{i:06d}.jpg", 1920, 1080, f"{i:064x}", f"{i // 1000:03d}")
                      for i in range(n))
    labelled = list(range(1, n + 1, 5))
    with p.db.write() as c:
        for i in labelled:
            insert_revision(c, i, "alice", "[]", i % 7, None, "manual", None, None, "save")
        refresh(c, labelled)
        stamp = now()
        for i in range(3, n + 1, 100):
            cur = c.execute("INSERT INTO image_notes (image_id, kind, author, owner, created_at, text) "
                            "VALUES (?, 'flag', 'carol', '', ?, 'bench')", (i, stamp))
            c.execute("INSERT INTO image_flags (image_id, kind, owner, note_id) VALUES (?, 'flag', '', ?)",
                      (i, cur.lastrowid))
    return p


def best_ms(fn, runs: int = 5) -> float:
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out) * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=100_000)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        p = build(Path(tmp) / "p", args.images)
        rows = []
        for flt in ("all", "unlabelled", "needs_second_pass", "flagged"):
            for sort in ("order", "name", "state", "fruits", "labellers"):
                total = p.list_count(flt)
                mid = (total // 2) // 8 * 8
                first = best_ms(lambda: p.list_images(flt, None, sort, True, offset=0, limit=8))
                middle = best_ms(lambda: p.list_images(flt, None, sort, False, offset=mid, limit=8))
                count = best_ms(lambda: p.list_count(flt))
                rows.append((flt, sort, total, first, middle, count))
                print(f"{flt:10s} {sort:9s} {total:7d} first page {first:7.1f} ms, middle {middle:7.1f} ms, "
                      f"count {count:5.1f} ms")
        p.close()
    worst = max(max(r[3], r[4]) for r in rows)
    md = ["## Image list (app): one page at 100,000 images" if args.images == 100_000 else
          f"## Image list (app): one page at {args.images} images", "",
          f"`python -m bench.image_list --images {args.images}` — best of 5, 8 rows a page; first page sorted "
          "descending, middle page ascending. Worst page: **{:.0f} ms** (goal: well under a second).".format(worst), "",
          "| filter | sort | images | first page | middle page | count |", "| --- | --- | ---: | ---: | ---: | ---: |"]
    md += [f"| {f} | {s} | {t} | {a:.1f} ms | {b:.1f} ms | {c:.1f} ms |" for f, s, t, a, b, c in rows]
    if not args.no_report:
        from bench.report import update_section

        print(update_section("image_list", "\n".join(md)))


if __name__ == "__main__":
    main()
