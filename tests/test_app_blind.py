"""Blind means blind: during a blind second pass the reviewer's client is sent nothing of the
first annotator's fruits — every websocket frame it receives is decoded and searched for
them — until the blind pass is submitted (after which the same search finds them: the probe
works)."""

from __future__ import annotations

import pytest

from dfpe.schema import Box, Fruit, Keypoint, Orientation

from .app_harness import AppUnderTest, make_project, password_of
from .raw_client import RawClient, login_cookie, numbers_and_text


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = AppUnderTest(make_project(tmp_path_factory.mktemp("blind") / "proj"),
                     users={"ann": "annotator", "rex": "reviewer"})
    yield a
    a.stop()


def _at(frac: float, size: int) -> float:
    return int(frac * size) + 0.375  # exact in float32, and never a whole number


def _found(values, text: str, coords: list[float]) -> list[float]:
    import numpy as np

    hits = [c for c in coords if np.any(np.abs(values - c) < 1e-3)]
    hits += [c for c in coords if f"{c:.1f}" in text or f"{c:g}" in text]
    return hits


def test_the_blind_reviewer_is_sent_none_of_the_first_annotators_fruits(app):
    project = app.app.project
    image = next(iter(project.page("unlabelled")))
    w, h = image.width, image.height
    a_fruits = [
        Fruit(box=Box(x1=_at(0.213, w), y1=_at(0.187, h), x2=_at(0.391, w), y2=_at(0.463, h)),
              orientation=Orientation.front, stem=Keypoint(x=_at(0.301, w), y=_at(0.203, h)),
              navel=Keypoint(x=_at(0.297, w), y=_at(0.441, h), visible=False)),
        Fruit(box=Box(x1=_at(0.611, w), y1=_at(0.517, h), x2=_at(0.733, w), y2=_at(0.769, h)),
              orientation=Orientation.back, stem=Keypoint(x=_at(0.671, w), y=_at(0.529, h)),
              navel=Keypoint(x=_at(0.667, w), y=_at(0.749, h))),
    ]
    project.save(image.id, "ann", a_fruits, None)
    coords = sorted({v for f in a_fruits for v in (f.box.x1, f.box.y1, f.box.x2, f.box.y2, f.stem.x, f.stem.y,
                                                    f.navel.x, f.navel.y)})

    cookie, _ = login_cookie(app.app.port, "rex", password_of("rex"))
    c = RawClient(app.app, cookie)
    try:
        s = c.session
        rp = next(p for p in s.panels if type(p).__name__ == "ReviewPanel")
        dp = next(p for p in s.panels if type(p).__name__ == "DisputesPanel")
        c.run(lambda: rp.set_mode("blind"))
        c.run(lambda: s.show(project.image(image.id)))
        assert s.image.id == image.id and s.fruits == []
        # rex labels blind, and tries every way to peek
        mine = [Fruit(box=Box(x1=_at(0.05, w), y1=_at(0.81, h), x2=_at(0.15, w), y2=_at(0.95, h)),
                      orientation=Orientation.front)]
        c.run(lambda: s.commit(mine))
        c.run(lambda: rp.set_mode("cross-verify"))  # refused: the blind pass is not submitted
        assert rp.mode == "blind"
        c.run(lambda: (setattr(rp, "mode", "cross-verify"), rp._load_target(), setattr(rp, "mode", "blind")))
        c.run(dp.refresh_queue)
        assert dp._rows == []
        c.run(lambda: s.set_annotator("ann"))  # typing her name
        assert s.annotator == "rex"
        c.run(lambda: s.show(project.image(image.id)))  # a reload of the image
        c.run(lambda: rp.set_mode("off"))  # leaving blind mode does not unlock this image
        c.run(lambda: rp.set_mode("cross-verify"))
        assert rp.mode == "off"
        c.run(lambda: rp.set_mode("blind"))
        before = list(c.frames)
        values, text = numbers_and_text(before)
        assert len(before) > 3 and values.size > 100  # the client was sent plenty: the image, the panels, its own fruit
        assert _found(values, text, [mine[0].box.x1, mine[0].box.y2])  # its own fruit is in there
        assert _found(values, text, coords) == [], "the blind reviewer was sent the first annotator's fruits"

        # submitted: now cross-verification shows her fruits, and the same probe finds them
        c.run(rp.submit)
        c.run(lambda: rp.set_mode("cross-verify"))
        assert rp.mode == "cross-verify" and rp.rev is not None and rp.rev.annotator == "ann"
        values, text = numbers_and_text(c.frames[len(before):])
        assert len(_found(values, text, coords)) >= len(coords) // 2
    finally:
        c.close()
