"""``dfpe train`` under ``torchrun --nproc-per-node 2`` (gloo on the CPU): each process takes its
share of every global batch, rank 0 alone logs and writes, the losses agree with one process's,
and a run resumes with another number of processes."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dfpe.errors import DfpeError
from dfpe.model import distributed
from dfpe.model.io import load_checkpoint
from dfpe.model.train import EpochSampler

ROOT = Path(__file__).resolve().parents[1]
#: Tiny: 8 renders of 128 px whole in a 128 px crop (zoom 0.2 of a 640 letterbox), 2 steps an epoch.
TRAIN = ["--batch", "4", "--size", "128", "--zoom", "0.18", "0.22", "--workers", "0", "--threads", "1",
         "--infer-size", "128", "--val-images", "4", "--lr", "0.1"]  # warm-up: 1e-3 … 4e-3 in these steps


@pytest.mark.parametrize(("n", "batch", "world"), [(10, 4, 2), (8, 4, 2), (7, 6, 3), (3, 4, 2)])
def test_sampler_shares_every_global_batch(n: int, batch: int, world: int) -> None:
    one = EpochSampler(n, seed=5, batch=batch)
    one.epoch = 2
    single = list(one)
    steps = [single[i:i + batch] for i in range(0, n, batch)]
    shares = []
    for rank in range(world):
        s = EpochSampler(n, seed=5, batch=batch, rank=rank, world=world)
        s.epoch = 2
        got = list(s)
        assert len(got) == len(s)
        shares.append(got)
    each = [-(-len(step) // world) for step in steps]
    pos = 0
    for step, k in zip(steps, each):
        together = [i for share in shares for i in share[pos:pos + k]]
        assert set(together) == set(step)  # the step's images, all of them, none from elsewhere
        if len(step) == batch:
            assert sorted(together) == sorted(step)  # a full step: shared out exactly
        pos += k
    assert all(len(share) == pos for share in shares)  # the same number of steps everywhere


def test_sampler_refuses_a_batch_that_does_not_divide() -> None:
    with pytest.raises(ValueError, match="must divide"):
        EpochSampler(10, 0, batch=5, rank=0, world=2)


def test_torchrun_environment_is_read_strictly() -> None:
    assert distributed.from_env({}) is None
    assert distributed.from_env({"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1"}) == distributed.Place(1, 2, 1)
    with pytest.raises(DfpeError, match="incomplete"):
        distributed.from_env({"RANK": "0"})
    with pytest.raises(DfpeError, match="outside WORLD_SIZE"):
        distributed.from_env({"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"})


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    synth = pytest.importorskip("dfpe.synth")
    root = tmp_path_factory.mktemp("ddp")
    synth.write_dataset(root / "synth", 8, seed=3, size=(128, 128), progress=False)
    return root / "synth"


def _run(args: list[str], processes: int) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    for k in distributed.ENV_VARS:
        env.pop(k, None)
    launch = [sys.executable, "-m", "dfpe.cli"]
    if processes > 1:
        launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}", "-m", "dfpe.cli"]
    return subprocess.Popen([*launch, "train", *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen[str]) -> str:
    try:
        out, err = proc.communicate(timeout=900)  # the machine may be busy: generous
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out + err
    return out + err


def test_two_processes_agree_with_one_and_resume_with_another_count(data: Path, tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    common = [str(data), "--val-data", str(data), "--epochs", "2", *TRAIN]
    procs = [_run([*common, "--out", str(one)], 1), _run([*common, "--out", str(two)], 2)]
    err_one, err_two = (_finish(p) for p in procs)
    # rank 0 alone logs and writes
    assert err_two.count("training on 8 images") == 1 and err_two.count("epoch 1: ") == 1, err_two
    assert sorted(p.name for p in two.iterdir()) == ["best.pt", "history.json", "history.png", "last.pt"]
    h1 = json.loads((one / "history.json").read_text())["history"]
    h2 = json.loads((two / "history.json").read_text())["history"]
    assert len(h1) == len(h2) == 2
    for a, b in zip(h1, h2):
        # the same global batches, the loss normalised over all of them: equal but for BatchNorm's
        # per-process statistics (2 images against 4) and the order of float sums. Measured:
        # 0.1-0.3 % apart; another seed on one process is about 1 % apart.
        assert math.isfinite(b["loss"]) and abs(a["loss"] - b["loss"]) <= 0.02 * a["loss"], (a["loss"], b["loss"])
        assert abs(a["heat"] - b["heat"]) <= 0.02 * a["heat"], (a["heat"], b["heat"])
    assert h1[1]["loss"] < h1[0]["loss"] and h2[1]["loss"] < h2[0]["loss"]  # both learn
    last1, last2 = load_checkpoint(one / "last.pt"), load_checkpoint(two / "last.pt")
    assert last2["meta"]["processes"] == 2 and "processes" not in last1["meta"]
    assert last1["iteration"] == last2["iteration"] == 4  # steps of the global batch
    # the same checkpoint, whoever wrote it (Adam's steps make the weights themselves differ)
    assert last1.keys() == last2.keys() and last1["train_model"].keys() == last2["train_model"].keys()
    assert last1["optimizer"]["state"].keys() == last2["optimizer"]["state"].keys()
    # resume the one-process run on two processes for a third epoch
    _finish(_run([str(data), "--val-data", str(data), "--epochs", "3", *TRAIN, "--out", str(one), "--resume"], 2))
    h = json.loads((one / "history.json").read_text())["history"]
    assert [r["epoch"] for r in h] == [1, 2, 3] and [r["loss"] for r in h[:2]] == [r["loss"] for r in h1]
    resumed = load_checkpoint(one / "last.pt")
    assert resumed["iteration"] == 6 and resumed["meta"]["processes"] == 2
    assert math.isfinite(h[2]["loss"])


def test_what_torchrun_cannot_run_is_refused_before_any_work(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dfpe.cli import app

    for k, v in {"RANK": "0", "WORLD_SIZE": "3", "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(k, v)
    runner = CliRunner()
    res = runner.invoke(app, ["train", str(tmp_path), "--batch", "4", "--device", "cpu"])
    assert res.exit_code == 1 and "--batch 4 is the global batch and must divide among the 3 processes" in res.output
    res = runner.invoke(app, ["train", str(tmp_path), "--register", "mine"])
    assert res.exit_code == 1 and "run it without torchrun" in res.output
    monkeypatch.delenv("LOCAL_RANK")
    res = runner.invoke(app, ["train", str(tmp_path)])
    assert res.exit_code == 1 and "torchrun environment incomplete" in res.output
