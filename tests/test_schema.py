"""Schema validation (DESIGN §3): bad values are rejected with the field and the value named."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint, ProjectSettings

IMG = ImageRecord(path="images/a.jpg", width=640, height=480)


def fruit(**kw):
    base = dict(box=Box(x1=10, y1=10, x2=100, y2=80), orientation="front",
                stem=Keypoint(x=12, y=40), navel=Keypoint(x=98, y=40, visible=False))
    base.update(kw)
    return Fruit(**base)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_rejected_naming_field(bad):
    with pytest.raises(ValidationError) as e:
        Box(x1=bad, y1=0, x2=10, y2=10)
    assert "x1" in str(e.value) and "finite" in str(e.value)
    with pytest.raises(ValidationError) as e:
        Keypoint(x=1, y=bad)
    assert "y" in str(e.value)


@pytest.mark.parametrize("coords", [(10, 0, 5, 10), (0, 10, 10, 10), (3, 3, 3, 3)])
def test_inverted_or_empty_box(coords):
    with pytest.raises(ValidationError) as e:
        Box(x1=coords[0], y1=coords[1], x2=coords[2], y2=coords[3])
    assert "inverted or empty" in str(e.value)


def test_box_from_corners_any_order():
    assert Box.from_corners((100, 5), (10, 80)).as_tuple() == (10, 5, 100, 80)


def test_unknown_orientation_named():
    with pytest.raises(ValidationError) as e:
        fruit(orientation="sideways")
    assert "'sideways'" in str(e.value) and "orientation" in str(e.value)


def test_outside_image_names_fruit_and_value():
    Annotation(image=IMG, annotator="a", fruits=[fruit(box=Box(x1=-1.5, y1=0, x2=641.9, y2=481))])
    with pytest.raises(ValidationError) as e:
        Annotation(image=IMG, annotator="a", fruits=[fruit(), fruit(box=Box(x1=0, y1=0, x2=700, y2=80))])
    assert "fruits[1].box" in str(e.value) and "700" in str(e.value)
    with pytest.raises(ValidationError) as e:
        Annotation(image=IMG, annotator="a", fruits=[fruit(navel=Keypoint(x=98, y=-20))])
    assert "fruits[0].navel" in str(e.value) and "-20" in str(e.value)


@pytest.mark.parametrize("path", ["/etc/passwd", "../x.jpg", "a/../../b.jpg", "", "a\\b.jpg"])
def test_image_path_must_stay_inside(path):
    with pytest.raises(ValidationError) as e:
        ImageRecord(path=path, width=1, height=1)
    assert "relative POSIX path" in str(e.value)


def test_settings_bounds_and_json_round_trip():
    s = ProjectSettings(m=1.5, reviewers=["bob"])
    assert ProjectSettings.model_validate_json(s.model_dump_json()) == s
    with pytest.raises(ValidationError):
        ProjectSettings(m=0.9)
    a = Annotation(image=IMG, annotator="alice", fruits=[fruit()])
    assert Annotation.model_validate_json(a.model_dump_json()) == a
    with pytest.raises(ValidationError):
        Fruit(box=Box(x1=0, y1=0, x2=1, y2=1), orientation="front", unknown_field=1)
