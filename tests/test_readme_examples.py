"""Every README example of convert, pose, init, add-images, status, import and export runs as
written on a copy of sample_data/ (issue 16: "every README example must run as written").

The ```bash blocks of those sections are read from README.md and run in order, each line in
bash, in a scratch folder holding ``sample_data/``. Paths that stand for the user's own data
(``/data/…``) are mapped onto folders made from sample_data; lines that need something other
than dfpe are in ``NOT_DFPE``. A new example in those sections is run too, so the README can
not drift from the code again.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .formats_data import write_image

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = ("pose", "convert", "init", "migrate-store", "add-images", "status", "import", "export")
#: Examples that need another program (Ultralytics is not a dependency; the PostgreSQL set-up
#: lines are what the test cluster of tests/pg.py stands for).
NOT_DFPE = ("yolo pose train", "pip install", "createdb")
#: A PostgreSQL address in an example: each one gets a fresh, empty schema of the test cluster.
DSN = re.compile(r"'?postgresql://[^\s']+'?")
#: The user's own data in the examples, and what stands for it here (relative to the scratch folder).
DATA = {
    "/data/orchard_2026_week2": "week2",
    "/data/orchard_2026": "sample_data/images",
    "/data/extra": "extra",
    "/data/alice_labels": "sample_data/labels/alice",
    "/data/yolo_dataset": "sample_data/out/yolo",
    "/data/annotations.json": "sample_data/out/coco.json",
    "/data/photos": "sample_data",
    "/backups/orchard.sqlite": "backups/orchard.sqlite",
}


def readme_examples() -> list[tuple[str, str]]:
    """(section, command line) for every line of the bash blocks of SECTIONS, in order; each
    block starts with ("section", "cd -"): a reader starts every block where the README does."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    out: list[tuple[str, str]] = []
    for m in re.finditer(r"^### `dfpe ([a-z-]+)`.*?(?=^### |\Z)", text, re.S | re.M):
        if m.group(1) not in SECTIONS:
            continue
        for block in re.findall(r"```bash\n(.*?)```", m.group(0), re.S):
            out.append((m.group(1), "cd -"))
            for line in block.splitlines():
                cmd = re.sub(r"\s+#.*$", "", line).strip()
                if cmd:
                    out.append((m.group(1), cmd))
    return out


def test_the_readme_has_the_examples() -> None:
    found = {s for s, _ in readme_examples()}
    assert found == set(SECTIONS)


@pytest.mark.slow
def test_every_readme_example_runs_on_sample_data(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    shutil.copytree(ROOT / "sample_data", tmp_path / "sample_data")
    (tmp_path / "extra").mkdir()
    write_image(tmp_path / "extra" / "extra_0.jpg", 320, 240, seed=1)
    write_image(tmp_path / "week2" / "w2_0.jpg", 320, 240, seed=2)
    write_image(tmp_path / "week2" / "w2_1.png", 200, 160, seed=3)
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "dfpe").write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m dfpe.cli "$@"\n')
    (bindir / "dfpe").chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    cwd = tmp_path
    ran = 0
    cluster: list = []
    for section, cmd in readme_examples():
        if cmd.startswith(NOT_DFPE):
            continue
        if DSN.search(cmd):
            if not cluster:
                try:
                    cluster.append(request.getfixturevalue("pg_cluster"))
                except pytest.skip.Exception:  # no PostgreSQL here (and not required): those lines only
                    cluster.append(None)
            if cluster[0] is None:
                continue
            cmd = DSN.sub(lambda m: shlex.quote(cluster[0].new_schema()), cmd)
        for k, v in DATA.items():
            cmd = cmd.replace(k, str(tmp_path / v))
        if cmd == "cd -":
            cwd = tmp_path
            continue
        if cmd.startswith("cd "):
            cwd = (cwd / shlex.split(cmd)[1]).resolve()
            continue
        assert cmd.startswith("dfpe "), f"README example in {section} is not a dfpe command: {cmd}"
        if " -q" not in cmd and section in ("convert", "import", "export", "init", "add-images"):
            cmd += " -q"
        r = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"README example failed ({section}): {cmd}\n{r.stdout}\n{r.stderr}"
        ran += 1
    assert ran >= 17
    # What the examples promise: a dataset, a COCO file, LabelMe with no dangling imagePath.
    sd = tmp_path / "sample_data"
    assert len(list((sd / "out" / "yolo" / "labels").glob("*/*.txt"))) == 20
    lm = list((sd / "lm").rglob("*.json"))
    assert len(lm) == 20
    import json

    for f in lm:
        image = (f.parent / json.loads(f.read_text())["imagePath"]).resolve()
        assert image.is_file(), f"{f}: dangling imagePath {image}"
