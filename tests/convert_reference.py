"""The byte-for-byte reference of ``dfpe convert --to yolo`` on bench/convert.py's folder.

``tests/fixtures/convert_reference.json`` was written by this module's ``__main__`` with
main's serial converter (before the parallel one): every output file's bytes, every image
link's target and every warning and skip. A faster converter must reproduce it exactly.
Regenerate only on purpose: ``python -m tests.convert_reference``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path

FIXTURE = Path(__file__).parent / "fixtures" / "convert_reference.json"
N_FILES = 48
#: Stems that clash get "-" + the first 10 hex digits of the SHA-1 of the image's absolute
#: path: shown as which file they hash, so the snapshot does not depend on the folder.
_STEM_HASH = re.compile(r"-([0-9a-f]{10})(?=\.)")


def make_folder(root: Path) -> Path:
    """bench/convert.py's generator (4 fruits each, overlapping pairs, JSON beside its JPEG),
    plus the cases with their own paths: an image only embedded as imageData, a duplicate
    fruit, a point of another kind, and a nested folder."""
    from bench.convert import generate

    generate(root, N_FILES, embed=False, beside=True)
    jpeg = (root / "img_00000.jpg").read_bytes()
    doc = json.loads((root / "img_00001.json").read_text())
    embedded = dict(doc, imagePath="only_embedded.jpg", imageData=base64.b64encode(jpeg).decode())
    (root / "only_embedded.json").write_text(json.dumps(embedded))
    dup = dict(doc, imagePath="img_00002.jpg")
    box = next(s for s in dup["shapes"] if s["shape_type"] == "rectangle")
    dup["shapes"] = [*dup["shapes"], box, {"label": "leaf", "points": [[1.0, 2.0]], "group_id": None,
                                           "shape_type": "point", "flags": {}}]
    (root / "dup.json").write_text(json.dumps(dup))
    (root / "sub").mkdir()
    shutil.copy(root / "img_00003.jpg", root / "sub" / "img_00003.jpg")
    (root / "sub" / "img_00003.json").write_text(json.dumps(dict(doc, imagePath="img_00003.jpg")))
    return root


def snapshot(src: Path, out: Path, warnings: list[str], skipped: list[tuple[str, str]]) -> dict[str, object]:
    """Every file under ``out`` (text, or 'link → target' relative to ``src``), with the two
    folders replaced by placeholders so that the snapshot does not depend on where it ran."""
    hashes = {hashlib.sha1(os.path.join(folder, n).encode()).hexdigest()[:10]: f"<sha1 of <SRC>{folder[len(str(src)):]}/{n}>"
              for folder, _, names in os.walk(src) for n in names}

    def clean(s: str) -> str:
        s = s.replace(str(out), "<OUT>").replace(str(src), "<SRC>")
        return _STEM_HASH.sub(lambda m: "-" + hashes.get(m.group(1), m.group(1)), s)

    files: dict[str, str] = {}
    for folder, _, names in os.walk(out):
        for n in names:
            p = Path(folder) / n
            rel = clean(p.relative_to(out).as_posix())
            if p.is_symlink():
                files[rel] = "link → " + clean(os.readlink(p))
            elif p.suffix in (".txt", ".yaml"):
                files[rel] = clean(p.read_text(encoding="utf-8"))
            else:
                files[rel] = "bytes " + base64.b64encode(p.read_bytes()).decode()[:64]
    return {"files": dict(sorted(files.items())), "warnings": [clean(w) for w in warnings],
            "skipped": [[clean(a), clean(b)] for a, b in skipped]}


def run(tmp: Path, **kw: object) -> dict[str, object]:
    from dfpe.formats.convert import convert

    src = make_folder(tmp / "src").resolve()
    out = tmp / "out"
    s = convert(src, out, "yolo", progress=False, skip_invalid=True, **kw)  # type: ignore[arg-type]
    assert s.written, s.failure
    return snapshot(src, out.resolve(), s.warnings, s.skipped)


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        FIXTURE.write_text(json.dumps(run(Path(d)), indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"wrote {FIXTURE}")
