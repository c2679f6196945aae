"""The review on sample_data/: bob's planned disagreements with alice (listed, machine-made,
in sample_data/README.md) are found, each exactly once with the right cause, and his small
second-person noise (σ 0.7 px) raises no dispute at all."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from dfpe.review.summary import agreement_summary
from dfpe.review.workflow import blind_compare_all
from dfpe.store import Project

SAMPLE = Path(__file__).resolve().parent.parent / "sample_data"
CAUSE_OF_KIND = {
    "navel_moved": "occluded_keypoint_position",
    "stem_moved": "occluded_keypoint_position",
    "visibility_flipped": "visibility",
    "orientation_swapped": "orientation",
    "fruit_missed": "missed_fruit",
}


def _planned() -> list[tuple[str, int, str]]:
    rows = re.findall(r"^\| `([^`]+)` \| (\d+) \| (\w+) \|", (SAMPLE / "README.md").read_text(), re.M)
    return [(name, int(i), kind) for name, i, kind in rows]


@pytest.fixture()
def project(tmp_path: Path) -> Project:
    if not (SAMPLE / "images").is_dir():
        pytest.fail("sample_data/ is missing: dfpe synth-sample sample_data --seed 7")
    shutil.copytree(SAMPLE, tmp_path / "sample", ignore=shutil.ignore_patterns(".dfpe"))
    p = Project.open(tmp_path / "sample")
    yield p
    p.close()


def test_every_planned_disagreement_and_nothing_else(project: Project) -> None:
    planned = _planned()
    assert len(planned) >= 5
    outs = blind_compare_all(project, actor="test")
    assert len(outs) == 8
    got = []
    for o in outs:
        for did in o.dispute_ids:
            d = project.dispute(did)
            name = Path(project.image(d.image_id).path).stem
            got.append((name, d.detail["a_index"], d.cause))
    want = [(name, i, CAUSE_OF_KIND[kind]) for name, i, kind in planned]
    assert sorted(got) == sorted(want)
    # the occluded-keypoint ones head the queue
    queue = project.disputes("open")
    n_occl = sum(1 for *_, c in want if c == "occluded_keypoint_position")
    assert [d.cause for d in queue[:n_occl]] == ["occluded_keypoint_position"] * n_occl


def test_sample_agreement_is_high_but_not_perfect(project: Project) -> None:
    blind_compare_all(project)
    s = agreement_summary(project)
    (pair,) = [p for p in s.pairs if p.mode == "blind"]
    assert (pair.a, pair.b, pair.images) == ("alice", "bob", 8)
    assert pair.only_a == 1 and pair.only_b == 0  # the one missed fruit
    assert 0.8 < pair.kappa_orientation < 1.0 and 0.8 < pair.kappa_visibility < 1.0
    assert pair.stats["iou"]["median"] > 0.95
    assert s.awaiting_second_pass == s.images - 4 - 8  # labelled once by alice, second pass for all by default
