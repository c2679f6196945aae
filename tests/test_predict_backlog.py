"""``dfpe predict M --into PROJECT`` on a backlog: skips what M already did, commits in short
transactions beside an annotator's saves, and stops on SIGTERM with whole batches only."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from dfpe.cli import app
from dfpe.model.io import save_checkpoint
from dfpe.model.network import FruitNet, NetConfig
from dfpe.store import Project
from tests.store_fixtures import fruit, write_image

TINY = NetConfig(widths=(8, 16, 24, 32, 48), blocks=(1, 1, 1), neck=24, neck4=16)
IMAGES = 40
runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained tiny net that fires everywhere: many fruits per image, so a run takes a while."""
    torch.manual_seed(0)
    net = FruitNet(TINY)
    with torch.no_grad():
        net.out_det.bias[0] = 1.0
    path = tmp_path_factory.mktemp("backlog_model") / "m.pt"
    save_checkpoint(path, net.eval(), {"trained_on": ["nothing"], "infer_size": 256})
    return path


@pytest.fixture()
def project(tmp_path: Path) -> Path:
    for i in range(IMAGES):
        write_image(tmp_path / "proj" / "images" / f"im{i:03d}.png", 256, 192, seed=i)
    Project.init(tmp_path / "proj", [tmp_path / "proj" / "images"], progress=False)
    return tmp_path / "proj"


def _proposal_batches(p: Project, name: str) -> list[int]:
    """Images per committed proposal transaction (the audit log has one entry per batch)."""
    return [e["detail"]["images"] for e in p.audit_log(limit=100_000)
            if e["action"] == "proposals" and e["detail"]["model"] == name]


def _predict(model: Path, proj: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "dfpe.cli", "predict", str(model), "--into", str(proj), "--name", "tiny", "--conf", "0.2", *extra],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_rerun_skips_images_with_proposals_from_the_model(model: Path, project: Path) -> None:
    first = sorted((project / "images").iterdir())[:5]
    res = runner.invoke(app, ["predict", str(model), *map(str, first), "--into", str(project), "--name", "tiny", "--conf", "0.2"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["predict", str(model), "--into", str(project), "--name", "tiny", "--conf", "0.2", "--commit-every", "16"])
    assert res.exit_code == 0, res.output
    assert "skipping 5 images that already have proposals from 'tiny'" in res.output
    p = Project.open(project)
    assert p.images_with_proposals("tiny") == IMAGES
    assert sum(_proposal_batches(p, "tiny")) == IMAGES  # nothing predicted twice
    assert _proposal_batches(p, "tiny")[1:] == [16, 16, 3]  # the backlog in batches of --commit-every
    res = runner.invoke(app, ["predict", str(model), "--into", str(project), "--name", "tiny"])
    assert res.exit_code == 0 and "nothing to do" in res.output
    # another model's name is another model: its proposals do not count
    res = runner.invoke(app, ["predict", str(model), *map(str, first[:2]), "--into", str(project), "--name", "other"])
    assert res.exit_code == 0 and "skipping" not in res.output
    assert p.images_with_proposals("other") == 2
    res = runner.invoke(app, ["predict", str(model), *map(str, first[:2]), "--into", str(project), "--name", "tiny", "--redo"])
    assert res.exit_code == 0, res.output
    assert sum(_proposal_batches(p, "tiny")) == IMAGES + 2


def test_annotators_save_while_a_backlog_is_predicted(model: Path, project: Path) -> None:
    """Saves from another connection go through while predict commits its batches: no lock
    error, no long wait, and the two really interleave."""
    p = Project.open(project)
    rows = p.page("all", limit=IMAGES)
    proc = _predict(model, project, "--batch", "1", "--commit-every", "2")
    waits, seen_during = [], set()
    base: dict[int, int | None] = {}
    try:
        k = 0
        while proc.poll() is None:
            done = p.images_with_proposals("tiny")
            if 0 < done < IMAGES:
                r = rows[k % len(rows)]
                t = time.perf_counter()
                rev = p.save(r.id, "ann", [fruit(10.0 + k % 50)], base_revision_id=base.get(r.id))
                waits.append(time.perf_counter() - t)
                base[r.id] = rev.id
                seen_during.add(done)
                k += 1
            time.sleep(0.01)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert p.images_with_proposals("tiny") == IMAGES
    assert len(waits) >= 5 and len(seen_during) >= 3, (len(waits), seen_during)  # saves between several batches
    assert max(waits) < 2.0, sorted(waits)[-3:]  # a short transaction at most in the way (machine busy)
    assert all(b <= 2 for b in _proposal_batches(p, "tiny"))


def test_sigterm_leaves_whole_batches_and_a_rerun_continues(model: Path, project: Path) -> None:
    p = Project.open(project)
    proc = _predict(model, project, "--batch", "1", "--commit-every", "3")
    try:
        deadline = time.monotonic() + 300
        while p.images_with_proposals("tiny") < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "predict finished before it could be interrupted"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "interrupted (SIGTERM)" in err and "run the same command again to continue" in err
    done = p.images_with_proposals("tiny")
    assert 3 <= done < IMAGES
    assert sum(_proposal_batches(p, "tiny")) == done  # every committed transaction whole, nothing half-written
    assert f"{done} images committed" in err
    proc = _predict(model, project, "--batch", "4", "--commit-every", "8")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert f"skipping {done} images" in err
    assert p.images_with_proposals("tiny") == IMAGES
    assert sum(_proposal_batches(p, "tiny")) == IMAGES
