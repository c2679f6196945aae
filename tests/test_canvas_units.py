"""The canvas and review parts that need no browser: Jump's rule, the full-size canvas,
the display table, marker shapes, the dispute header, the texture note."""

from __future__ import annotations

import numpy as np
import pytest

from app.adjust import ViewAdjust
from app.framing import CanvasSize
from app.goto import resolve_jump, storage_key
from app.images import display_factor, display_note
from app.markers import ring_segments, square_segments
from app.panels.disputes import summary_text

from .app_harness import make_project


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    from dfpe.store import Project

    p = Project.open(make_project(tmp_path_factory.mktemp("units") / "proj"), progress=False)
    yield p
    p.close()


def test_jump_positions_names_and_parts_of_names(project):
    rows = project.page("all", None, 0, 1000)
    assert resolve_jump(project, "3", "all", None).id == rows[2].id
    assert resolve_jump(project, "#3", "all", None).id == rows[2].id
    target = rows[-1]
    stem = target.name.rsplit(".", 1)[0]
    assert resolve_jump(project, target.name, "all", None).id == target.id
    assert resolve_jump(project, stem.upper(), "all", None).id == target.id
    digits = "".join(c for c in stem if c.isdigit())[-6:]
    if digits.startswith("0"):  # sample_data: "000033" is a name, not image #33
        assert resolve_jump(project, digits, "all", None).id == target.id
    with pytest.raises(ValueError, match="no image #999"):
        resolve_jump(project, "#999", "all", None)
    with pytest.raises(ValueError, match="no image whose name contains"):
        resolve_jump(project, "no-such-file", "all", None)
    with pytest.raises(ValueError, match="no image whose name contains '99999'"):
        resolve_jump(project, "99999", "all", None)  # past the filter's end: looked up as a name


def test_storage_key_is_per_project_and_user(project):
    assert storage_key(project, "alice") != storage_key(project, "bob")
    assert storage_key(project, "alice") == storage_key(project, "alice")


def test_canvas_size_keeps_the_full_size_through_adaptive_resolution():
    c = CanvasSize()
    assert c.update(1400, 900) == (1400, 900)
    assert c.update(1225, 787) == (1400, 900)  # the same aspect, rendered smaller: not the canvas
    assert c.update(1000, 900) == (1000, 900)  # a resized window (another aspect)
    assert c.update(0, 0) == (1000, 900)


def test_view_adjust_table():
    assert ViewAdjust().identity and np.array_equal(ViewAdjust().lut(), np.arange(256, dtype=np.uint8))
    lut = ViewAdjust(gamma=2.0).lut()
    assert lut[0] == 0 and lut[255] == 255 and lut[64] > 64 and np.all(np.diff(lut.astype(int)) >= 0)
    rgb = np.full((4, 4, 3), 100, np.uint8)
    out = ViewAdjust(brightness=0.1).apply(rgb)
    assert out is not rgb and int(out[0, 0, 0]) == 126 and int(rgb[0, 0, 0]) == 100  # a copy; the input kept


def test_marker_shapes():
    seg = ring_segments(10, 20, 5, -1, dashed=True, n=12)
    assert seg.shape == (6, 2, 3) and np.allclose(np.hypot(seg[..., 0] - 10, seg[..., 1] - 20), 5)
    assert ring_segments(0, 0, 1, 0, dashed=False, n=12).shape == (12, 2, 3)
    sq = square_segments(0, 0, 2, 0)
    assert sq.shape == (4, 2, 3) and np.abs(sq[..., :2]).max() == 2


def test_dispute_header_counts():
    text = summary_text({"occluded_keypoint_position": 2, "visibility": 3, "box": 1, "_tier": 5})
    assert text.startswith("**6 open** dispute(s): 2 on an occluded keypoint's position, "
                           "3 more involving an occluded keypoint (these first)")
    assert "3 visibility" in text and "1 box" in text and "+" not in text
    assert summary_text({"_tier": 0}) == "_No open disputes._"


def test_texture_note():
    assert display_factor(4096, 3000) == 1.0 and display_note(4096, 3000) == ""
    assert display_note(6000, 4000).startswith("shown downscaled to 4096×2731 (×0.68)")
