"""The agreement summary and `dfpe review-report` on a real project in tmp_path."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from dfpe.cli import app
from dfpe.review.summary import agreement_summary
from dfpe.review.workflow import blind_compare, cross_verify
from dfpe.schema import Orientation
from dfpe.store import Project

from .review_fixtures import W, H, moved, noise_project, spheroid_fruit


def _scene() -> list:
    return [
        spheroid_fruit(200, 200, 150, 40, 90, navel_visible=False),  # front, navel occluded
        spheroid_fruit(500, 300, 180, -30, 100),  # back
        spheroid_fruit(780, 420, 160, 20, 60),  # front
    ]


@pytest.fixture()
def project(tmp_path: Path, pg_dsn: str | None) -> Project:
    """On SQLite and on PostgreSQL (``pg_dsn``): the report's JSON queries differ between them."""
    p = noise_project(tmp_path / "proj", 5, seed=1, db=pg_dsn)
    ids = [r.id for r in p.page("all")]
    s = _scene()
    # image 0: bob flips fruit 0's orientation and calls fruit 2's navel occluded
    p.save(ids[0], "alice", s, None)
    p.save(ids[0], "bob", [s[0].model_copy(update={"orientation": Orientation.back}), s[1],
                           moved(s[2], "navel", 0, 0, visible=False)], None)
    # image 1: identical
    p.save(ids[1], "alice", s, None)
    p.save(ids[1], "bob", s, None)
    # image 2: cross-verified by carol: fruit 0 agreed, fruit 1's navel disputed, fruit 2 "not a fruit"
    rev = p.save(ids[2], "alice", s, None)
    cross_verify(p, ids[2], "carol", rev.id, 0, "agreed")
    cross_verify(p, ids[2], "carol", rev.id, 1, "disputed", moved(s[1], "navel", 30, 0), "navel further right")
    cross_verify(p, ids[2], "carol", rev.id, 2, "disputed", None, "a leaf")
    # images 3 and 4: alice only — awaiting a second pass
    p.save(ids[3], "alice", s[:1], None)
    p.save(ids[4], "alice", s[:2], None)
    blind_compare(p, ids[0])
    yield p
    p.close()


def test_summary_kappa_and_counts_by_hand(project: Project) -> None:
    s = agreement_summary(project)
    blind = next(x for x in s.pairs if x.mode == "blind")
    cross = next(x for x in s.pairs if x.mode == "cross")
    assert (blind.a, blind.b, blind.images, blind.matched) == ("alice", "bob", 2, 6)
    # orientation, A = [F B F F B F], B = [B B F F B F]: p_o = 5/6, p_e = (4·3 + 2·3)/36 = 1/2 → κ = 2/3
    assert blind.kappa_orientation == pytest.approx(2 / 3, abs=1e-4)
    assert blind.agreement_orientation == pytest.approx(5 / 6, abs=1e-4)
    # visibility over 12 keypoints: A occluded 2, visible 10; B occluded 3, visible 9; 11 agree
    # p_e = (2·3 + 10·9)/144 = 2/3 → κ = (11/12 − 2/3)/(1/3) = 3/4
    assert blind.kappa_visibility == pytest.approx(0.75, abs=1e-4)
    assert blind.confusion_orientation == [[3, 1], [0, 2]]
    assert blind.disputed_pairs == 2 and blind.causes["orientation"] == 1 and blind.causes["visibility"] == 1
    assert blind.stats["iou"]["median"] == pytest.approx(1.0) and blind.stats["iou"]["n"] == 6
    # cross: 2 pairs compared (one agreed, one with the moved navel), 1 fruit only in A
    assert (cross.a, cross.b, cross.matched, cross.only_a, cross.images) == ("alice", "carol", 2, 1, 1)
    assert cross.stats["kp_dist_px"]["max"] == pytest.approx(30.0)
    assert cross.causes["missed_fruit"] == 1 and cross.causes["keypoint_position"] == 1
    assert s.verdicts == {"carol": {"agreed": 1, "disputed": 2}}
    # disputes in the store: 2 blind (orientation, visibility) + 2 cross
    assert s.disputes["open"] == 4
    assert s.disputes["by_primary_cause"]["orientation"]["open"] == 1
    assert s.disputes["by_pair"]["alice vs bob (blind)"]["open"] == 2
    # images 3 and 4 wait for a second person; image 1 (labelled twice) for its comparison
    assert s.awaiting_second_pass == 3 and len(s.awaiting_paths) == 3
    assert s.awaiting_comparison == 1
    assert s.awaiting_by_annotator == {"alice": 2}
    json.loads(s.to_json())  # JSON-clean (no NaN, no numpy types)


def test_review_report_command_writes_html_json_csv(project: Project, tmp_path: Path) -> None:
    out = tmp_path / "report"
    res = CliRunner().invoke(app, ["review-report", str(project.root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "κ orientation 0.667" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["awaiting_second_pass"] == 3 and len(summary["pairs"]) == 2
    html = (out / "index.html").read_text()
    pngs = re.findall(r"src=['\"]([^'\"]+\.png)['\"]", html)
    assert len(pngs) == 3
    for name in pngs:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "fruit_pairs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 + 2
    flipped = [r for r in rows if r["orientation_a"] != r["orientation_b"]]
    assert len(flipped) == 1 and flipped[0]["causes"] == "orientation"
    with open(out / "awaiting_second_pass.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 3
    with open(out / "annotator_pairs.csv") as fh:
        pairs = list(csv.DictReader(fh))
    assert float(pairs[0]["kappa_visibility"]) == pytest.approx(0.75, abs=1e-3)


def test_cli_compare_disputes_resolve(project: Project, tmp_path: Path) -> None:
    r = CliRunner()
    res = r.invoke(app, ["review-compare", str(project.root), "-q", "--by", "lead"])
    assert res.exit_code == 0, res.output
    assert "2 double-annotated images, 1 compared now" in res.output and "0 disputes opened" in res.output
    assert project.image_count("done") >= 1  # the identical pair is done once compared
    res = r.invoke(app, ["disputes", str(project.root), "--json"])
    queue = json.loads(res.output)
    assert len(queue) == 4 and queue[0]["priority"] >= queue[-1]["priority"]
    first = queue[0]["id"]
    res = r.invoke(app, ["resolve", str(project.root), str(first), "--take", "b", "--by", "lead", "-m", "checked"])
    assert res.exit_code == 0, res.output
    res = r.invoke(app, ["resolve", str(project.root), str(first), "--take", "b", "--by", "lead", "-m", "again"])
    assert res.exit_code == 1 and "already resolved" in res.output
    res = r.invoke(app, ["disputes", str(project.root), "--status", "resolved"])
    assert "lead" in res.output and "checked" in res.output


def test_report_on_a_project_without_second_pass(tmp_path: Path) -> None:
    img_dir = tmp_path / "p" / "images"
    img_dir.mkdir(parents=True)
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(img_dir / "only.png")
    with Project.init(tmp_path / "p", [img_dir], progress=False) as p:
        s = agreement_summary(p)
        assert s.pairs == [] and s.awaiting_second_pass == 0 and s.disputes["open"] == 0
    res = CliRunner().invoke(app, ["review-report", str(tmp_path / "p"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert "Annotator pairs" in (tmp_path / "r" / "index.html").read_text()
    res = CliRunner().invoke(app, ["review-report", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2 and "no such project" in res.output


def test_review_settings_command(project: Project) -> None:
    r = CliRunner()
    res = r.invoke(app, ["review-settings", str(project.root)])
    assert res.exit_code == 0 and "second_pass_fraction = 1.0" in res.output and "→ 5 images selected" in res.output
    res = r.invoke(app, ["review-settings", str(project.root), "--fraction", "0.4", "--seed", "3",
                         "--reviewers", "carol, dave", "--dyaw", "4", "--by", "lead"])
    assert res.exit_code == 0, res.output
    s = project.settings
    assert (s.second_pass_fraction, s.second_pass_seed, s.reviewers, s.dispute_dyaw_deg) == (0.4, 3, ["carol", "dave"], 4.0)
    from dfpe.review import select_second_pass

    want = int(select_second_pass([row.sha256 for row in project.page("all")], 0.4, 3).sum())
    assert f"→ {want} images selected" in res.output
    assert any(e["action"] == "settings" and e["actor"] == "lead" for e in project.audit_log())
    res = r.invoke(app, ["review-settings", str(project.root), "--fraction", "1.5"])
    assert res.exit_code == 1 and "second_pass_fraction" in res.output


def test_dyaw_is_broken_down_by_yaw(project: Project) -> None:
    s = agreement_summary(project)
    blind = next(x for x in s.pairs if x.mode == "blind")
    bins = blind.dyaw_by_yaw
    assert list(bins) == ["0-15", "15-30", "30-45", "45-60", "60-90"]
    # five same-orientation pairs with a valid pose: yaws 40, -30, 20 (image 0 minus the flipped one) and image 1
    assert sum(v["n"] for v in bins.values()) == blind.stats["dyaw"]["n"]
    assert bins["15-30"]["n"] >= 1 and bins["30-45"]["n"] >= 1


def test_cli_resolve_refuses_a_party_when_reviewers_are_configured(project: Project) -> None:
    r = CliRunner()
    assert r.invoke(app, ["review-compare", str(project.root), "-q", "--by", "lead"]).exit_code == 0
    d = json.loads(r.invoke(app, ["disputes", str(project.root), "--json"]).output)[0]
    a, b = project.dispute(d["id"]).detail["a_annotator"], project.dispute(d["id"]).detail["b_annotator"]
    project.update_settings(reviewers=["carol", b])  # b is a reviewer, and a party here
    for party in (a, b):
        res = r.invoke(app, ["resolve", str(project.root), str(d["id"]), "--take", "b", "--by", party, "-m", "mine"])
        assert res.exit_code == 1 and "may not settle" in res.output, res.output
    assert project.dispute(d["id"]).status == "open"
    res = r.invoke(app, ["resolve", str(project.root), str(d["id"]), "--take", "b", "--by", "carol", "-m", "checked"])
    assert res.exit_code == 0, res.output
