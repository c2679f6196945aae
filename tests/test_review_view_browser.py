"""Review you can read, in a real chromium on sample_data (alice labelled 20 images, bob 8 of
them with six deliberate disagreements): who labelled an image, stem and navel drawn apart
for every annotator (visible vs occluded too), the dispute header's counts, the dispute
framed when it opens, and an agreement panel that fits its column.

Pixels are read from screenshots (artifacts/app/reviewview_*.png) at the positions the
server's view of the camera gives.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from app.overlay import NAVEL, STEM
from app.view import image_to_screen, screen_scale

from .app_harness import ARTIFACTS, harness, settles_where, wait_for
from .test_app_browser import canvas_box, clear_notifications, field, open_as, to_page
from .test_review_browser import settle

pytestmark = pytest.mark.browser
SAMPLE = Path(__file__).resolve().parent.parent / "sample_data"


def _both_labelled() -> str:
    """The first image alice and bob both labelled with a visible stem and an occluded
    keypoint in alice's labels (what the peek and cross-verify tests look at), by its number."""
    from dfpe.formats.labelme import read_labelme

    for path in sorted((SAMPLE / "labels" / "bob").glob("*.json")):
        fruits = read_labelme(SAMPLE / "labels" / "alice" / path.name, roots=[SAMPLE]).annotation.fruits
        kps = [kp for f in fruits for kp in (f.stem, f.navel) if kp is not None]
        if any(f.stem is not None and f.stem.visible for f in fruits) and any(not kp.visible for kp in kps):
            return path.stem.rsplit("_", 1)[-1]
    raise AssertionError("sample_data: no image of bob's has a visible stem and an occluded keypoint")


BOTH = _both_labelled() if (SAMPLE / "labels" / "bob").is_dir() else "000000"


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("reviewview"), {"newbie": "reviewer", "annie": "annotator"}) as e:
        if not (e["project"] / "labels" / "alice").is_dir():
            pytest.fail("these tests need sample_data/ (alice's and bob's labels)")
        yield e


def shot(page, name: str) -> np.ndarray:
    from PIL import Image

    png = page.screenshot(path=str(ARTIFACTS / f"reviewview_{name}.png"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def centred(page, cam, box: tuple[float, float, float, float], tol_px: float) -> bool:
    """Whether ``box``'s centre is at the centre of the canvas left of the control panel."""
    cbox = canvas_box(page)
    cx, cy = image_to_screen((box[0] + box[2]) / 2, (box[1] + box[3]) / 2, cam)
    return abs(cx * cbox["width"] - (cbox["width"] - 430) / 2) <= tol_px and abs(cy - 0.5) * cbox["height"] <= tol_px


def like(px: np.ndarray, colour) -> np.ndarray:
    """Pixels (n, 3) of ``colour``'s hue: the same dominant channel, clearly saturated, and
    (for the red stem) not the cyan/magenta of an annotator's own colour."""
    px = px.astype(int)
    ok = (px.argmax(axis=1) == int(np.argmax(colour))) & (px.max(axis=1) - px.min(axis=1) > 80)
    if int(np.argmax(colour)) == 0:  # red: green and blue both low (magenta has blue high)
        ok &= (px[:, 0] - px[:, 2] > 80) & (px[:, 0] - px[:, 1] > 80)
    else:  # blue: red low (magenta has red high), green clearly below blue (cyan has it high)
        ok &= (px[:, 2] - px[:, 0] > 80) & (px[:, 2] - px[:, 1] > 50)
    return ok


def patch(img: np.ndarray, xy: tuple[float, float], r: int = 1) -> np.ndarray:
    x, y = int(round(xy[0])), int(round(xy[1]))
    return img[y - r: y + r + 1, x - r: x + r + 1].reshape(-1, 3)


def reach(img: np.ndarray, xy: tuple[float, float], step: tuple[int, int], colour, limit: int = 40) -> int:
    """How many pixels from ``xy`` along ``step`` stay ``colour``."""
    x, y = int(round(xy[0])), int(round(xy[1]))
    n = 0
    while n < limit and like(img[y + (n + 1) * step[1], x + (n + 1) * step[0]][None], colour).all():
        n += 1
    return n


def ring(img: np.ndarray, xy: tuple[float, float], radius: float, colour) -> float:
    """Share of directions round ``xy`` in which ``colour`` is drawn somewhere between 0.7 and
    1.3 × ``radius`` (an annulus, so a line blurred by the browser's resolution still counts)."""
    t = np.linspace(0, 2 * np.pi, 72, endpoint=False)[:, None]
    rr = radius * np.linspace(0.7, 1.3, 9)[None, :]
    xs = np.round(xy[0] + rr * np.cos(t)).astype(int)
    ys = np.round(xy[1] + rr * np.sin(t)).astype(int)
    hit = like(img[ys.ravel(), xs.ravel()], colour).reshape(xs.shape)
    return float(hit.any(axis=1).mean())


def panel(session, name: str):
    return next(p for p in session.panels if type(p).__name__ == name)


def go_to(page, s, text: str) -> None:
    clear_notifications(page)
    jump = field(page, "Jump to")
    jump.fill(text)
    page.get_by_role("button", name="Go", exact=True).click()
    wait_for(lambda: s.image is not None and text in s.image.name, what=f"image {text}")
    s.worker.idle()


def test_a_labelled_image_says_who_labelled_it_and_shows_their_labels(env):
    page, s = open_as(env, "newbie")
    project = env["app"].app.project
    env["page"], env["s"] = page, s
    go_to(page, s, BOTH)
    alice = project.head(s.image.id, "alice")
    want = f"alice labelled this image ({len(alice.fruits)} fruits)"
    wait_for(lambda: want in page.locator("body").inner_text(), what=f"'{want}' on the page")
    assert "bob labelled this image" in page.locator("body").inner_text()
    clear_notifications(page)
    page.get_by_role("button", name="View alice's labels").click()
    wait_for(lambda: s.client.scene.get_handle_by_name("/review/peek/v0/box") is not None, what="alice's labels drawn")
    s.worker.idle()
    page.mouse.move(5, 5)
    import time

    time.sleep(0.5)
    img = shot(page, "peek_alice")
    f = next(f for f in alice.fruits if f.stem is not None and f.stem.visible)
    assert like(patch(img, to_page(page, s, f.stem.x, f.stem.y)), STEM).all()
    page.get_by_role("button", name="Hide alice's labels").click()
    wait_for(lambda: s.client.scene.get_handle_by_name("/review/peek/v0/box") is None, what="alice's labels hidden")
    wait_for(lambda: "read-only" not in page.locator("body").inner_text(), what="the view note gone")
    assert want in page.locator("body").inner_text()


def test_a_blind_pass_sees_only_how_many_labelled_and_an_annotator_cannot_view(env):
    """In a tab of its own (a blind pass stays blind until it is submitted, so the reviewer's
    main tab, which cross-verifies this image next, must not start one)."""
    page, s = open_as(env, "newbie")
    go_to(page, s, BOTH)
    rp = panel(s, "ReviewPanel")
    s.run(lambda: rp.set_mode("blind"))
    wait_for(lambda: "2 other annotators labelled this image (hidden: blind pass)" in page.locator("body").inner_text(),
             what="others counted, not named, in blind mode")
    body = page.locator("body").inner_text()
    assert "alice labelled" not in body and "bob labelled" not in body
    assert not page.get_by_role("button", name="View alice's labels").is_visible()
    s.run(lambda: rp.set_mode("off"))  # leaving blind mode unsubmitted does not lift the blindness
    s.worker.idle()
    assert "hidden: blind pass" in page.locator("body").inner_text()
    assert "alice labelled" not in page.locator("body").inner_text()
    page.context.close()
    # an annotator (no reviewer role) is told who labelled it, but may not view or cross-verify
    page, a = open_as(env, "annie")
    go_to(page, a, BOTH)
    wait_for(lambda: "needs the reviewer role" in page.locator("body").inner_text(), what="the role note")
    assert "alice labelled this image" in page.locator("body").inner_text()
    assert not page.get_by_role("button", name="View alice's labels").is_visible()
    assert not page.get_by_role("button", name="Cross-verify alice").is_visible()
    page.context.close()


def cross_verify_alice(page, s, project):
    """Press "Cross-verify alice" and wait for it: the review panel and alice's fruits."""
    page.get_by_role("button", name="Cross-verify alice").click()
    rp = panel(s, "ReviewPanel")
    wait_for(lambda: rp.mode == "cross-verify" and rp.rev is not None and rp.rev.annotator == "alice",
             what="cross-verifying alice")
    return rp, project.head(s.image.id, "alice").fruits


def test_cross_verify_draws_stem_and_navel_apart_visible_and_occluded(env):
    page, s = env["page"], env["s"]
    project = env["app"].app.project
    clear_notifications(page)
    rp, fruits = cross_verify_alice(page, s, project)
    r = 6.0  # MARKER_PX: the marker's half-size on screen

    def look_at(j: int, name: str) -> np.ndarray:
        b = fruits[j].box
        s.run(lambda: (setattr(rp, "k", j), rp.editor.start(rp._fruit()),
                       s.frame_box((b.x1, b.y1, b.x2, b.y2)), rp._redraw()))
        s.worker.idle()
        settle(s)  # the framing has landed: the camera the points are mapped with is the one shown
        time.sleep(0.3)
        clear_notifications(page)
        page.mouse.move(5, 5)
        return shot(page, name)

    import time

    j = next(j for j, f in enumerate(fruits) if f.stem is not None and f.stem.visible)
    img = look_at(j, "cross_visible_stem")
    stem = to_page(page, s, fruits[j].stem.x, fruits[j].stem.y)
    # a visible stem: a filled red square (its corner is filled too; a disc's would not be)
    assert like(patch(img, stem), STEM).all(), patch(img, stem)
    # The marker's extent as drawn (its on-screen size follows the rendered resolution, which
    # viser lowers while busy): a square fills the point 3/4 of the way to both of its edges
    # on the diagonal; a disc does not (that point lies 1.06 radii out).
    right, down = reach(img, stem, (1, 0), STEM), reach(img, stem, (0, 1), STEM)
    assert right >= 2 and down >= 2, (right, down)
    assert like(patch(img, (stem[0] + 0.75 * right, stem[1] + 0.75 * down), 0), STEM).all()
    if fruits[j].navel is not None and fruits[j].navel.visible:  # and a visible navel: a blue disc
        assert like(patch(img, to_page(page, s, fruits[j].navel.x, fruits[j].navel.y)), NAVEL).all()
    j, which = next((j, w) for j, f in enumerate(fruits) for w in ("navel", "stem")
                    if getattr(f, w) is not None and not getattr(f, w).visible)
    img = look_at(j, f"cross_occluded_{which}")
    kp = getattr(fruits[j], which)
    xy = to_page(page, s, kp.x, kp.y)
    colour = NAVEL if which == "navel" else STEM
    # an occluded keypoint: hollow (the photo shows through its centre), a dashed outline round it
    assert not like(patch(img, xy), colour).any(), patch(img, xy)
    if which == "navel":
        share = ring(img, xy, 1.3 * r, NAVEL)
        assert 0.15 <= share <= 0.9, share
    assert "■ stem" in rp.info.content and "● navel" in rp.info.content
    s.run(lambda: rp.set_mode("off"))
    wait_for(lambda: rp.mode == "off", what="review mode off")


def half_size(img: np.ndarray, xy: tuple[float, float], colour) -> tuple[float, float]:
    """A filled square's half-size in page px, across and down, from its centre."""
    across = (reach(img, xy, (1, 0), colour) + reach(img, xy, (-1, 0), colour) + 1) / 2
    down = (reach(img, xy, (0, 1), colour) + reach(img, xy, (0, -1), colour) + 1) / 2
    return across, down


def test_review_markers_are_marker_px_on_screen_once_the_camera_lands(env):
    """Markers are sized in image units for the zoom at draw time; a view framed afterwards
    (``C``, ``V``, the wheel, a framing the browser applies late) must still show them at
    MARKER_PX, not at whatever size the earlier zoom gave them."""
    import time

    from app.panels.review_overlay import MARKER_PX

    page, s = env["page"], env["s"]
    project = env["app"].app.project
    go_to(page, s, BOTH)
    clear_notifications(page)
    rp, fruits = cross_verify_alice(page, s, project)
    j = min((j for j, f in enumerate(fruits) if f.stem is not None and f.stem.visible),
            key=lambda j: fruits[j].box.x2 - fruits[j].box.x1)  # the smallest: framing zooms in most
    b = fruits[j].box
    s.run(lambda: (s.reset_view(), setattr(rp, "k", j), rp.editor.start(rp._fruit()), rp._redraw()))
    s.worker.idle()
    settle(s)
    s.run(lambda: s.frame_box((b.x1, b.y1, b.x2, b.y2)))  # the camera moves after the markers were drawn
    s.worker.idle()
    # framed: zoomed well in from the whole-image view, the fruit centred left of the panel
    settles_where(s, lambda cam: screen_scale(cam) > 2 and centred(page, cam, (b.x1, b.y1, b.x2, b.y2), 5),
                  "the camera at rest on the framed fruit")
    s.worker.idle()
    time.sleep(0.4)
    clear_notifications(page)
    page.mouse.move(5, 5)
    img = shot(page, "markers_after_framing")
    stem = to_page(page, s, fruits[j].stem.x, fruits[j].stem.y)
    across, down = half_size(img, stem, STEM)
    assert abs(across - MARKER_PX) <= 1.5 and abs(down - MARKER_PX) <= 1.5, (across, down)
    s.run(lambda: rp.set_mode("off"))
    wait_for(lambda: rp.mode == "off", what="review mode off")


def test_dispute_header_counts_and_the_dispute_is_framed_with_both_versions_apart(env):
    page, s = env["page"], env["s"]
    project = env["app"].app.project
    from dfpe.review.workflow import blind_compare_all

    blind_compare_all(project, actor="test")
    open_ = project.disputes("open", limit=1000)
    occl_pos = sum(1 for d in open_ if d.cause == "occluded_keypoint_position")
    tier = sum(1 for d in open_ if d.priority >= 100)
    moved = (SAMPLE / "README.md").read_text().count("_moved |")
    assert occl_pos == moved > 0 and tier > occl_pos  # sample_data's moved occluded points, and more in the tier
    dp = panel(s, "DisputesPanel")
    s.run(dp.refresh_queue)
    s.worker.idle()
    text = dp.summary.content
    assert f"**{len(open_)} open**" in text and f"{occl_pos} on an occluded keypoint's position" in text, text
    assert f"{tier - occl_pos} more involving an occluded keypoint" in text, text
    assert "+" not in text.split("by cause")[0]
    d = next(x for x in open_ if x.cause == "occluded_keypoint_position")
    s.run(lambda: dp.open(d.id))
    wait_for(lambda: dp.active and dp.current is not None and dp.current.id == d.id, what="the dispute open")
    s.worker.idle()
    from dfpe.schema import Fruit

    a, b = Fruit.model_validate(d.detail["a_fruit"]), Fruit.model_validate(d.detail["b_fruit"])
    x1, y1 = min(a.box.x1, b.box.x1), min(a.box.y1, b.box.y1)
    x2, y2 = max(a.box.x2, b.box.x2), max(a.box.y2, b.box.y2)
    # zoomed onto the fruit (both annotators' boxes), not the whole frame, centred left of the panel
    settles_where(s, lambda cam: screen_scale(cam) > 1.5 and centred(page, cam, (x1, y1, x2, y2), 5),
                  "the camera at rest on the disputed fruit")
    clear_notifications(page)
    page.mouse.move(5, 5)
    img = shot(page, "dispute_framed")
    for f in (a, b):  # both annotators: a visible stem is a filled red square
        kp = f.stem
        if kp is not None and kp.visible:
            assert like(patch(img, to_page(page, s, kp.x, kp.y)), STEM).all()
        kp = f.navel
        if kp is not None and not kp.visible:
            assert not like(patch(img, to_page(page, s, kp.x, kp.y)), NAVEL).any()
    s.run(dp.deactivate)
    s.worker.idle()


def test_agreement_panel_names_pairs_and_fits_its_column(env):
    page, s = env["page"], env["s"]
    b = page.get_by_role("button", name="Compute agreement", exact=True)
    if not b.is_visible():
        page.get_by_text("Agreement", exact=True).first.click()
    b.click()
    ap = panel(s, "AgreementPanel")
    wait_for(lambda: ap.summary is not None and ap.images, timeout=90, what="the agreement summary")
    labels = [p.label for p in ap.summary.pairs]
    assert labels and all(" vs " in x for x in labels)
    body = page.locator("body").inner_text()
    assert "pair 0" not in body
    for x in labels:
        assert x in body
    wait_for(lambda: page.locator("img").count() >= len(labels) + 1, what="the plots in the page")
    # every plot is drawn for the column: shown at no less than 75 % of its own pixels
    plots = [x for x in page.locator("img").all()
             if x.evaluate("e => e.naturalWidth") >= 200 and x.bounding_box() is not None]
    assert len(plots) >= len(labels) + 1
    for img_loc in plots:
        box = img_loc.bounding_box()
        natural = img_loc.evaluate("e => [e.naturalWidth, e.naturalHeight]")
        assert box["width"] >= 0.75 * natural[0], (box, natural)
    # no text cut off: nothing in the panel is wider than its column
    over = page.evaluate("""() => Array.from(document.querySelectorAll('table, p, li')).filter(
        e => e.scrollWidth > e.clientWidth + 2 && e.offsetParent !== null).length""")
    assert over == 0
    for k, img_loc in enumerate(plots[:2]):
        img_loc.scroll_into_view_if_needed()
        shot(page, f"agreement_{k}")
