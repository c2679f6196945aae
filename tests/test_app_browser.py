"""The annotation app in a real chromium against the real server and a real project store.

Image pixels are mapped to screen pixels through the server's own view of each browser's
camera (``app.view.image_to_screen_px``), so every assertion is about image pixels in the
store. Screenshots of each step go to artifacts/app/.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from app.image_actions import box_only
from app.view import image_to_screen
from dfpe.geometry import pose_of_fruits

from .app_harness import ARTIFACTS, app_and_browser, login, wait_for

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1400, "height": 900}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    users = {"tester": "admin", "tester2": "annotator", "tester3": "annotator", "twin": "annotator"}
    with app_and_browser(tmp_path_factory.mktemp("app"), users=users) as e:
        yield e


def shot(page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"))


def open_as(env, name: str, context=None):
    """A new page signed in as ``name``; returns (page, its server-side session)."""
    app = env["app"]
    before = {id(s) for s in app.sessions()}
    ctx = context or env["browser"].new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    login(page, app, name)
    session = wait_for(lambda: next(s for s in app.sessions() if id(s) not in before), what="a new session")
    wait_for(lambda: session.image is not None, what="the first image")
    assert session.annotator == name == session.identity.user
    session.worker.idle()
    return page, session


def field(page, label: str):
    """The input next to a viser GUI label (viser's text inputs carry no id to label them by)."""
    return page.locator(f"xpath=//label[normalize-space(.)='{label}']/ancestor::*[.//input][1]//input").first


def canvas_box(page) -> dict:
    boxes = [c.bounding_box() for c in page.locator("canvas").all()]
    return max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])


def to_page(page, session, u: float, v: float) -> tuple[float, float]:
    """Page (CSS) pixel of image pixel (u, v). The camera reports the canvas in device pixels,
    which viser's adaptive resolution changes, so go through normalised screen coordinates."""
    box = canvas_box(page)
    sx, sy = image_to_screen(u, v, session.camera())
    return box["x"] + sx * box["width"], box["y"] + sy * box["height"]


def clear_notifications(page) -> None:
    """Notifications float over the top-left of the canvas; close them before pointing there."""
    for btn in page.locator(".mantine-Notification-root button").all():
        try:
            btn.click(timeout=1000)
        except Exception:  # noqa: BLE001 - it may have closed itself meanwhile
            pass


def click(page, xy: tuple[float, float]) -> None:
    clear_notifications(page)
    page.mouse.click(*xy)


def drag(page, a: tuple[float, float], b: tuple[float, float], steps: int = 12) -> None:
    clear_notifications(page)
    page.mouse.move(*a)
    page.mouse.down()
    page.mouse.move(a[0] + (b[0] - a[0]) * 0.1, a[1] + (b[1] - a[1]) * 0.1, steps=3)
    page.mouse.move(*b, steps=steps)
    page.mouse.up()


def select(session, i: int) -> None:
    """Select fruit ``i`` on the session's worker (a session's state is the worker's alone:
    selecting from the test thread raced a redraw the worker was still doing)."""
    session.run(lambda: session.select(i))
    assert session.worker.idle(20)


def tool(session, name: str) -> None:
    """Pick a tool on the session's worker (it announces the change to the panels)."""
    session.run(lambda: session.interaction.set_tool(name))
    assert session.worker.idle(20)


def head(env, session, name: str):
    return env["app"].app.project.head(session.image.id, name)


def wait_head(env, session, name: str, pred, what: str):
    return wait_for(lambda: (r := head(env, session, name)) is not None and pred(r) and r, what=what)


def test_draw_box_and_keypoints_land_in_store_within_a_pixel(env):
    page, s = open_as(env, "tester")
    if s.image.width <= 700:
        s.run(lambda: s.reset_view(scale=1.0))
    assert s.worker.idle(20)
    shot(page, "01_opened")
    w, h = s.image.width, s.image.height
    box = (0.30 * w, 0.30 * h, 0.55 * w, 0.70 * h)
    n0 = len(s.fruits)
    drag(page, to_page(page, s, box[0], box[1]), to_page(page, s, box[2], box[3]))
    rev = wait_head(env, s, "tester", lambda r: len(r.fruits) == n0 + 1, "the new box in the store")
    b = rev.fruits[-1].box
    for got, want in zip((b.x1, b.y1, b.x2, b.y2), box):
        assert abs(got - want) <= 1.0, (b, box)
    wait_for(lambda: s.tool == "stem", what="the tool moving on to stem")
    shot(page, "02_box")
    stem = (0.42 * w, 0.33 * h)
    navel = (0.44 * w, 0.64 * h)
    click(page, to_page(page, s, *stem))
    rev = wait_head(env, s, "tester", lambda r: r.fruits[-1].stem is not None, "the stem")
    click(page, to_page(page, s, *navel))
    rev = wait_head(env, s, "tester", lambda r: r.fruits[-1].navel is not None, "the navel")
    f = rev.fruits[-1]
    assert abs(f.stem.x - stem[0]) <= 1 and abs(f.stem.y - stem[1]) <= 1, f.stem
    assert abs(f.navel.x - navel[0]) <= 1 and abs(f.navel.y - navel[1]) <= 1, f.navel
    assert f.stem.visible and f.navel.visible and f.orientation.value == "front"
    s.worker.idle()
    shot(page, "03_keypoints_and_pose")
    env["page1"], env["s1"] = page, s


def test_drag_keypoint_moves_it(env):
    page, s = env["page1"], env["s1"]
    select(s, len(s.fruits) - 1)
    f = s.fruits[-1]
    start = to_page(page, s, f.stem.x, f.stem.y)
    scale = 1.0 / (to_page(page, s, f.stem.x + 100, f.stem.y)[0] - start[0]) * 100
    dx, dy = 30.0, 18.0  # screen px
    drag(page, start, (start[0] + dx, start[1] + dy))
    want = (f.stem.x + dx * scale, f.stem.y + dy * scale)
    rev = wait_head(env, s, "tester", lambda r: abs(r.fruits[-1].stem.x - f.stem.x) > 2, "the dragged stem")
    got = rev.fruits[-1].stem
    assert abs(got.x - want[0]) <= 1.0 and abs(got.y - want[1]) <= 1.0, (got, want)
    assert rev.fruits[-1].navel == f.navel  # the other point stayed
    s.worker.idle()
    shot(page, "04_dragged_stem")


def test_toggle_orientation_and_visibility(env):
    page, s = env["page1"], env["s1"]
    i = len(s.fruits) - 1
    select(s, i)
    page.mouse.move(5, 5)
    page.keyboard.press("f")  # hotkey
    wait_head(env, s, "tester", lambda r: r.fruits[i].orientation.value == "back", "orientation back (F)")
    page.get_by_role("button", name="Stem visible/occluded (1)").click()  # button
    wait_head(env, s, "tester", lambda r: not r.fruits[i].stem.visible, "stem occluded")
    page.keyboard.press("2")
    rev = wait_head(env, s, "tester", lambda r: not r.fruits[i].navel.visible, "navel occluded (2)")
    assert rev.fruits[i].orientation.value == "back"
    page.keyboard.press("f")
    wait_head(env, s, "tester", lambda r: r.fruits[i].orientation.value == "front", "orientation front again")
    s.worker.idle()
    shot(page, "05_toggled")


def test_pose_text_matches_library(env):
    page, s = env["page1"], env["s1"]
    i = len(s.fruits) - 1
    select(s, i)
    rev = head(env, s, "tester")
    pose = pose_of_fruits(rev.fruits, m=s.settings().m, pixel_sigma=s.settings().pixel_sigma)
    loc = page.locator(f".dfpe-pose[data-fruit='{i + 1}']")
    loc.wait_for(timeout=10000)
    text = loc.inner_text()
    m = re.search(r"roll (-?[\d.]+)° · yaw (−?[\d.]+)° \((−?\d+)…(−?\d+)°\)", text)
    assert m, text
    roll, yaw, lo, hi = (float(x.replace("−", "-")) for x in m.groups())
    assert abs(roll - pose.roll_deg[i]) <= 0.051 and abs(yaw - pose.yaw_deg[i]) <= 0.051, (text, pose.row(i))
    # the interval is the signed yaw's (the |yaw| interval carried to the yaw's side)
    want_lo, want_hi = sorted((float(np.copysign(pose.yaw_abs_lo_deg[i], pose.yaw_deg[i])),
                               float(np.copysign(pose.yaw_abs_hi_deg[i], pose.yaw_deg[i]))))
    assert abs(lo - want_lo) <= 0.5 and abs(hi - want_hi) <= 0.5, text
    # the 3D overlay exists in this client's scene: ellipse, stem–navel line, axis arrow, spheroid
    for part in ("ellipse", "sn", "axis", "spheroid"):
        assert s.client.scene.get_handle_by_name(f"/fruits/{i}/pose/{part}") is not None, part
    shot(page, "06_pose")


def test_undo_redo_deeper_than_ten(env):
    page, s = env["page1"], env["s1"]
    i = len(s.fruits) - 1
    select(s, i)
    before = head(env, s, "tester").fruits
    for _ in range(12):
        page.keyboard.press("f")
    wait_head(env, s, "tester", lambda r: len(env["app"].app.project.history(s.image.id, "tester")) >= 12,
              "twelve more revisions")
    s.worker.idle()
    for _ in range(12):
        page.keyboard.press("Control+z")
    wait_head(env, s, "tester", lambda r: r.fruits == before, "twelve undos back to the start")
    page.keyboard.press("Control+y")
    wait_head(env, s, "tester", lambda r: r.fruits[i].orientation != before[i].orientation, "one redo")
    page.keyboard.press("Control+z")
    wait_head(env, s, "tester", lambda r: r.fruits == before, "undone again")


def test_reload_loses_nothing(env):
    page, s = env["page1"], env["s1"]
    image_id = s.image.id
    stored = head(env, s, "tester").fruits
    page.reload()
    app = env["app"]
    s2 = wait_for(lambda: next(x for x in app.sessions() if x is not s and x.annotator == "tester"),
                  what="the reloaded session (name remembered by the browser)")
    s2.worker.idle()
    if s2.image.id != image_id:
        s2.run(lambda: s2.show(app.app.project.image(image_id)))
        s2.worker.idle()
    assert s2.fruits == stored
    assert len(s2.client.scene.get_handle_by_name("/fruits/0/box") and s2.fruits) == len(stored)
    shot(page, "07_reloaded")
    env["s1"] = s2


def test_two_annotators_on_one_image_both_kept(env):
    app = env["app"]
    page_a, a = env["page1"], env["s1"]
    page_b, b = open_as(env, "tester2")
    b.run(lambda: b.show(app.app.project.image(a.image.id)))
    b.worker.idle()
    tool(a, "box")
    tool(b, "box")
    w, h = a.image.width, a.image.height
    n_a = len(a.fruits)
    drag(page_b, to_page(page_b, b, 0.70 * w, 0.10 * h), to_page(page_b, b, 0.85 * w, 0.30 * h))
    drag(page_a, to_page(page_a, a, 0.05 * w, 0.75 * h), to_page(page_a, a, 0.20 * w, 0.95 * h))
    rb = wait_head(env, b, "tester2", lambda r: len(r.fruits) == 1, "tester2's box")
    ra = wait_head(env, a, "tester", lambda r: len(r.fruits) == n_a + 1, "tester's new box")
    assert abs(rb.fruits[0].box.x1 - 0.70 * w) <= 1 and abs(ra.fruits[-1].box.x1 - 0.05 * w) <= 1
    a.worker.idle()
    b.worker.idle()
    assert len(a.fruits) == n_a + 1 and len(b.fruits) == 1  # nobody sees the other's work
    shot(page_a, "08_two_annotators_a")
    shot(page_b, "08_two_annotators_b")
    page_b.context.close()


def test_corrupt_image_shows_error_card_and_navigation_continues(env):
    page, s = env["page1"], env["s1"]
    app = env["app"].app
    rows = app.project.page("all", None, 0, 100)
    victim = rows[-1]
    backup = victim.abs_path.read_bytes()
    app.images.forget(victim.abs_path)
    victim.abs_path.write_bytes(b"\xff\xd8\xff not really a jpeg")
    try:
        field(page, "Jump to").fill(victim.name)
        held = bool(box_only(s.fruits))  # the test before left a fruit with only a box here
        page.get_by_role("button", name="Go", exact=True).click()
        if held:  # the first Go points it out and stays (issue 16 item 15); the second goes
            page.get_by_text("Fruit without keypoints").first.wait_for(timeout=10000)
            page.get_by_role("button", name="Go", exact=True).click()
        card = page.locator(".dfpe-error-card")
        card.wait_for(timeout=10000)
        assert victim.path in card.inner_text()
        shot(page, "09_error_card")
        page.keyboard.press("a")
        wait_for(lambda: s.image.id != victim.id and s.image_error is None, what="navigation past the bad image")
        card.wait_for(state="hidden", timeout=10000)
    finally:
        victim.abs_path.write_bytes(backup)
        app.images.forget(victim.abs_path)


def test_navigation_filter_and_progress(env):
    page, s = env["page1"], env["s1"]
    first = s.image.id
    project = env["app"].app.project
    page.keyboard.press("d")
    wait_for(lambda: s.image.id != first, what="next image (D)")
    s.worker.idle()
    # the position is carried across steps, not recounted: it must still be the true one
    assert s.index == project.index_of(s.image.id, s.filter, s.annotator)
    page.keyboard.press("a")
    wait_for(lambda: s.image.id == first, what="previous image (A)")
    s.worker.idle()
    assert s.index == project.index_of(s.image.id, s.filter, s.annotator)
    nav = next(p for p in s.panels if type(p).__name__ == "NavigationPanel")
    page.locator(f"[id='{nav.filter._impl.uuid}']").click()
    page.get_by_role("option", name="mine", exact=True).click()
    wait_for(lambda: s.filter == "mine", what="filter 'mine' chosen in the dropdown")
    s.worker.idle()
    assert s.count == env["app"].app.project.image_count("mine", "tester") >= 1
    s.run(lambda: s.set_filter("all"))
    s.worker.idle()
    shot(page, "10_navigation")


def test_export_writes_files_inside_exports_only(env, tmp_path):
    s = env["s1"]
    project = env["app"].app.project
    panel = next(p for p in s.panels if type(p).__name__ == "ExportPanel")
    page = env["page1"]
    button = page.get_by_role("button", name="Export", exact=True)
    if not button.is_visible():
        page.get_by_text("Export", exact=True).first.click()  # the folder starts collapsed
    # outside the project's exports/: refused, with a message, nothing written
    for bad, says in ((str(tmp_path / "abs_out"), "not an absolute path"), ("../escape", "'..' is not allowed")):
        panel.out.value = bad
        button.click()
        try:
            page.get_by_text(says).first.wait_for(timeout=20000)
        except Exception as exc:  # say what the page and the server showed instead
            raise AssertionError(f"no {says!r} after Export with {bad!r} ({type(exc).__name__}); page: "
                                 f"{page.locator('body').inner_text()[-600:]!r}; worker idle: {s.worker.idle(1)}") from None
        clear_notifications(page)
    assert not (tmp_path / "abs_out").exists() and not (project.root / "escape").exists()
    panel.out.value = "run1"
    out = project.root / "exports" / "run1" / "yolo"
    button.click()
    wait_for(lambda: (out / "data.yaml").exists() or any(out.rglob("*.txt")), timeout=60, what="the YOLO export")
    wait_for(lambda: "exported as yolo" in panel.result.content, what="the export report")
    assert panel.bar.value == 100.0  # the bar was driven to the end
    row = [e for e in project.audit_log(limit=100000) if e["action"] == "export"][-1]
    assert row["actor"] == s.identity.user and row["detail"]["out"] == str(out)
    assert row["session"].startswith(s.identity.sid) and row["peer"].startswith("127.0.0.1:")
    shot(page, "11_export")


def proposal(s, x: float, conf: float, top: float = 0.1, keypoints: bool = True):
    """A model's proposal on ``s``'s image: a box 0.1 wide and 0.2 tall from (x, top) (shares
    of the image), back-facing with both keypoints, or front-facing with none."""
    from dfpe.schema import Box, Fruit, Keypoint, Orientation, Provenance

    w, h = s.image.width, s.image.height
    x *= w
    kp = {"stem": Keypoint(x=x + 0.05 * w, y=(top + 0.02) * h, confidence=0.9),
          "navel": Keypoint(x=x + 0.05 * w, y=(top + 0.18) * h, confidence=0.9)} if keypoints else {}
    return Fruit(box=Box(x1=x, y1=top * h, x2=x + 0.1 * w, y2=(top + 0.2) * h),
                 orientation=Orientation.back if keypoints else Orientation.front,
                 provenance=Provenance.model, confidence=conf, **kp)


def test_proposals_accept_one_all_above_threshold_and_reject(env):
    page, s = env["page1"], env["s1"]
    project = env["app"].app.project
    w, h = s.image.width, s.image.height
    project.put_proposals(s.image.id, "default", [proposal(s, x, conf) for x, conf in ((0.05, 0.9), (0.25, 0.6), (0.45, 0.1))])
    s.run(lambda: s.show(project.image(s.image.id)))
    s.worker.idle()
    n0 = len(s.fruits)
    assert len(s.proposals) == 3 and s.visible_proposals() == [0, 1]  # threshold 0.3 hides the 0.1 one
    assert s.client.scene.get_handle_by_name("/proposals/2/box") is None
    # click inside the first proposal's box selects it; Enter accepts it
    tool(s, "edit")
    s.worker.idle()
    click(page, to_page(page, s, 0.07 * w, 0.2 * h))
    wait_for(lambda: s.selected_proposal == 0,
             what=f"the clicked proposal selected ({s.selected}, {s.tool}, {[f.box for f in s.fruits]})")
    shot(page, "12_proposals")
    page.keyboard.press("Enter")
    rev = wait_head(env, s, "tester", lambda r: len(r.fruits) == n0 + 1, "one accepted proposal")
    got = rev.fruits[-1]
    assert got.provenance.value == "model" and got.annotator == "tester" and got.confidence == 0.9
    assert rev.provenance == "model"
    wait_for(lambda: len(s.proposals) == 2, what="the accepted proposal leaving the list")
    page.keyboard.press("k")  # accept all ≥ threshold: only the 0.6 one is left above 0.3
    rev = wait_head(env, s, "tester", lambda r: len(r.fruits) == n0 + 2, "accept all above threshold")
    wait_for(lambda: len(s.proposals) == 1, what="the low-confidence proposal kept")
    page.keyboard.press("x")
    wait_for(lambda: s.proposals == [] and project.proposals(s.image.id)[-1].fruits == [], what="reject")
    assert len(head(env, s, "tester").fruits) == n0 + 2
    s.worker.idle()
    shot(page, "13_accepted")


def test_enter_with_no_proposal_selected_takes_them_best_first(env):
    page, s = env["page1"], env["s1"]
    project = env["app"].app.project
    project.put_proposals(s.image.id, "default", [proposal(s, x, conf, top=0.5, keypoints=False)
                                                  for x, conf in ((0.05, 0.5), (0.25, 0.9), (0.45, 0.2))])
    s.run(lambda: (s.show(project.image(s.image.id)), s.select(None)))
    s.worker.idle()
    n0 = len(head(env, s, "tester").fruits) if head(env, s, "tester") else 0
    assert s.selected_proposal is None and s.visible_proposals() == [0, 1]
    clear_notifications(page)
    page.mouse.move(5, 5)
    for conf in (0.9, 0.5):  # the most confident first, then the next
        page.keyboard.press("Enter")
        rev = wait_head(env, s, "tester", lambda r: len(r.fruits) == n0 + 1, f"the {conf} proposal accepted")
        assert rev.fruits[-1].confidence == conf, [f.confidence for f in rev.fruits]
        n0 += 1
        s.worker.idle()
    assert [p.confidence for p in s.proposals] == [0.2]  # under the threshold: Enter leaves it
    page.keyboard.press("Enter")
    wait_for(lambda: "No proposal" in page.locator("body").inner_text(), what="the nothing-to-accept notice")
    assert len(head(env, s, "tester").fruits) == n0
    s.run(lambda: s.run_action("reject_all"))
    s.worker.idle()


def test_preannotate_runs_the_model_or_says_why_not(env):
    page, s = env["page1"], env["s1"]
    panel = next(p for p in s.panels if type(p).__name__ == "PreannotatePanel")
    button = page.get_by_role("button", name="Run model on this image")
    if not button.is_visible():
        page.get_by_text("Pre-annotate", exact=True).first.click()
    button.click()
    from dfpe.model.io import DEFAULT_WEIGHTS

    if DEFAULT_WEIGHTS.exists():
        wait_for(lambda: env["app"].app.project.proposals(s.image.id), timeout=120, what="model proposals stored")
        # the notice names the loaded model, in this tab and in the others
        tabs = [x for x in env["app"].sessions() if not x.closed]
        assert s in tabs
        for tab in tabs:
            notice = next(p for p in tab.panels if type(p).__name__ == "PreannotatePanel").notice
            wait_for(lambda: "loaded on first use" not in notice.content and s.app.model.describe() in notice.content,
                     what="the loaded model named in the Pre-annotate notice")
    else:
        wait_for(lambda: "no pre-annotation model" in panel.notice.content, what="the no-model notice")
        assert s.app.model.status() is not None
    s.worker.idle()
    shot(page, "14_preannotate")


def test_bad_values_floods_and_a_vanishing_client_leave_the_store_sound(env):
    import asyncio
    from types import SimpleNamespace

    app = env["app"].app
    a = env["s1"]
    page_b, b = open_as(env, "tester3")
    b.run(lambda: b.show(app.project.image(a.image.id)))
    b.worker.idle()
    revisions_before = len(app.project.history(a.image.id, "tester"))
    nan = float("nan")
    rect = a.handler(a.interaction.on_rect)
    click = a.handler(a.interaction.on_click)
    bad = [SimpleNamespace(client=a.client, screen_min=(nan, nan), screen_max=(0.5, 0.5)),
           SimpleNamespace(client=a.client, screen_min=(-1e308, 0.1), screen_max=(1e308, 0.9))]
    clicks = [SimpleNamespace(client=a.client, ray_origin=(nan, 0, 0), ray_direction=(0, 0, 1)),
              SimpleNamespace(client=a.client, ray_origin=(0, 0, -10), ray_direction=(0, 0, -1))]

    async def flood() -> None:
        for _ in range(3000):
            for e in bad:
                await rect(e)
            for e in clicks:
                await click(e)

    import threading

    flooder = threading.Thread(target=lambda: asyncio.run(flood()))  # playwright owns this thread's loop
    flooder.start()
    # meanwhile the other annotator works normally, in the browser
    w, h = b.image.width, b.image.height
    tool(b, "box")
    drag(page_b, to_page(page_b, b, 0.6 * w, 0.6 * h), to_page(page_b, b, 0.7 * w, 0.75 * h))
    wait_head(env, b, "tester3", lambda r: len(r.fruits) == 1, "tester3's box during the flood")
    flooder.join(60)
    assert a.worker.idle(60)
    assert len(app.project.history(a.image.id, "tester")) == revisions_before  # nothing bad was saved
    # a client that goes away in the middle of a drag
    select(b, 0)
    f = b.fruits[0]
    start = to_page(page_b, b, f.box.x2, f.box.y2)
    page_b.mouse.move(*start)
    page_b.mouse.down()
    page_b.mouse.move(start[0] + 40, start[1] + 30, steps=8)
    page_b.context.close()
    wait_for(lambda: b.closed, what="the vanished client's session closed")
    rev = app.project.head(a.image.id, "tester3")
    box = rev.fruits[0].box
    assert 0 <= box.x1 < box.x2 <= w and 0 <= box.y1 < box.y2 <= h
    assert app.project.db.integrity_check() == "ok"
    # and the first client still answers
    a.run(lambda: a.step(1))
    assert a.worker.idle(20)


def test_copy_previous_image(env):
    page, s = env["page1"], env["s1"]
    project = env["app"].app.project
    mine = project.page("mine", "tester", 0, 100)
    src = max(mine, key=lambda r: len(project.head(r.id, "tester").fruits))
    dst = project.neighbour(src.id, 1, "all", "tester")
    if project.head(dst.id, "tester") is not None:  # make the next image clean for this annotator
        s.run(lambda: (s.show(dst), s.commit([])))
        s.worker.idle()
    s.run(lambda: s.show(dst))
    s.worker.idle()
    page.mouse.move(5, 5)
    page.keyboard.press("r")
    rev = wait_head(env, s, "tester", lambda r: len(r.fruits) > 0, "fruits copied from the previous image")
    want = [f.box for f in project.head(src.id, "tester").fruits
            if f.box.x2 <= dst.width and f.box.y2 <= dst.height]
    assert [f.box for f in rev.fruits][: len(want)] == want
    assert all(f.annotator == "tester" for f in rev.fruits)


def test_preannotate_all_unlabelled_with_a_real_network(env, tmp_path):
    """An untrained FruitNet checkpoint: nonsense boxes, but the whole real path (torch, decode,
    proposals in the store, progress, cancel) runs."""
    from dfpe.model.io import save_checkpoint
    from dfpe.model.network import FruitNet, NetConfig

    from app.model_runner import ModelRunner

    import torch

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, FruitNet(NetConfig()), {"note": "untrained, for the app test"})
    page, s = env["page1"], env["s1"]
    app = env["app"].app
    old = app.model
    app.model = ModelRunner(str(ckpt))
    try:
        panel = next(p for p in s.panels if type(p).__name__ == "PreannotatePanel")
        todo = [r.id for r in app.project.page("unlabelled", None, 0, 1000)]
        assert todo, "the sample project has unlabelled images"
        button = page.get_by_role("button", name="Run on all unlabelled")
        if not button.is_visible():
            page.get_by_text("Pre-annotate", exact=True).first.click()
        before = panel._thread  # an earlier run's finished thread must not count as this one
        button.click()
        wait_for(lambda: panel._thread is not before and panel._thread is not None and not panel._thread.is_alive(),
                 timeout=180, what="the batch run to finish")
        missing = [app.project.image(i).path for i in todo if not app.project.proposals(i)]
        assert not missing, f"no proposals for {missing}"
        for i in todo:
            for f in app.project.proposals(i)[-1].fruits:
                assert f.provenance.value == "model" and f.confidence is not None
        # a second run, cancelled at once, stops
        button.click()
        page.get_by_role("button", name="Cancel run").click()
        wait_for(lambda: not panel._thread.is_alive(), timeout=60, what="the cancelled run to stop")
        shot(page, "15_preannotate_all")
    finally:
        app.model = old


def test_box_corner_and_centre_handles(env):
    page, s = env["page1"], env["s1"]
    tool(s, "edit")
    w, h = s.image.width, s.image.height
    from dfpe.schema import Box, Fruit, Orientation

    s.run(lambda: s.commit([*s.fruits, Fruit(box=Box(x1=0.6 * w, y1=0.4 * h, x2=0.8 * w, y2=0.6 * h),
                                             orientation=Orientation.front)], select=len(s.fruits)))
    s.worker.idle()
    i = s.selected
    b0 = s.fruits[i].box
    a = to_page(page, s, b0.x2, b0.y2)  # bottom-right corner handle
    scale = (to_page(page, s, b0.x2 + 100, b0.y2)[0] - a[0]) / 100
    drag(page, a, (a[0] + 20, a[1] + 15))
    rev = wait_head(env, s, "tester", lambda r: abs(r.fruits[i].box.x2 - b0.x2) > 2, "the resized box")
    b1 = rev.fruits[i].box
    tol = max(1.0, 0.6 / scale)  # the mouse lands on whole page pixels: half a page pixel, in image pixels
    assert abs(b1.x2 - (b0.x2 + 20 / scale)) <= tol and abs(b1.y2 - (b0.y2 + 15 / scale)) <= tol, (b0, b1, scale)
    assert (b1.x1, b1.y1) == (b0.x1, b0.y1)
    s.worker.idle()
    c = to_page(page, s, (b1.x1 + b1.x2) / 2, (b1.y1 + b1.y2) / 2)  # the centre handle moves the box
    drag(page, c, (c[0] - 30, c[1] - 10))
    rev = wait_head(env, s, "tester", lambda r: abs(r.fruits[i].box.x1 - b1.x1) > 2, "the moved box")
    b2 = rev.fruits[i].box
    assert abs((b2.x1 - b1.x1) + 30 / scale) <= tol and abs((b2.y1 - b1.y1) + 10 / scale) <= tol, (b1, b2, scale)
    assert abs(b2.width - b1.width) < 1e-6 and abs(b2.height - b1.height) < 1e-6
    s.worker.idle()
    shot(page, "16_box_handles")


def test_same_name_in_two_windows_conflict_reloads_instead_of_overwriting(env):
    app = env["app"].app
    page_a, a = open_as(env, "twin")
    page_b, b = open_as(env, "twin", context=env["browser"].new_context(viewport=VIEWPORT))
    image = app.project.image(a.image.id)
    b.run(lambda: b.show(image))
    a.run(lambda: a.show(image))
    a.worker.idle()
    b.worker.idle()
    w, h = image.width, image.height
    drag(page_a, to_page(page_a, a, 0.1 * w, 0.1 * h), to_page(page_a, a, 0.2 * w, 0.3 * h))
    wait_head(env, a, "twin", lambda r: len(r.fruits) == 1, "window A's box")
    # window B still holds the older head: its edit must not silently overwrite A's
    drag(page_b, to_page(page_b, b, 0.5 * w, 0.5 * h), to_page(page_b, b, 0.6 * w, 0.7 * h))
    rev = app.project.head(image.id, "twin")
    # B's drag reaches the server asynchronously: wait until B has reacted to the conflict
    wait_for(lambda: b.fruits == rev.fruits, what="window B reloading the latest version")
    b.worker.idle()
    rev = app.project.head(image.id, "twin")
    assert len(rev.fruits) == 1 and abs(rev.fruits[0].box.x1 - 0.1 * w) <= 1  # A's work kept
    assert b.fruits == rev.fruits  # B reloaded the latest version and said so
    page_a.context.close()
    page_b.context.close()


def test_an_image_switch_reads_the_image_once_for_every_panel(env):
    """Heads, first labellers, proposals and notes are read in one snapshot that the session
    and the panels share (one round trip on PostgreSQL); nothing of the image is read again."""
    from app.image_actions import hold_before_leaving

    s = env["s1"]
    project = env["app"].app.project
    s.run(lambda: (s.set_filter("all") if s.filter != "all" else None, s.show(project.neighbour(None, 1))))
    assert s.worker.idle(20)
    statements: list[str] = []
    s.run(lambda: s.project.db.conn.set_trace_callback(statements.append))  # the worker's own connection
    try:
        for _ in range(3):
            before = s.image.id
            s.run(lambda: hold_before_leaving(s))  # an earlier test's box-only fruit: said once, then it goes on
            assert s.worker.idle(20)
            statements.clear()
            s.run(lambda: s.step(1))
            assert s.worker.idle(20)
            assert s.image.id != before, "the switch did not happen"
            text = [" ".join(q.split()) for q in statements]
            assert "BEGIN" in text, text
            begin, commit = text.index("BEGIN"), text.index("COMMIT")
            assert commit - begin - 1 == 6, text[begin:commit]
            again = [q for q in text[:begin] + text[commit + 1:]
                     if any(t in q for t in ("FROM heads", "FROM proposals", "FROM image_notes", "FROM image_flags"))]
            assert again == [], again
            # besides: the walk (next, position, count, the one after); not counted, the account's check
            # of each callback and the shared dispute queue's refresh (their number depends on timing)
            rest = [q for q in text if "FROM users" not in q and "FROM disputes" not in q]
            assert len(rest) <= 12, rest
    finally:
        s.run(lambda: s.project.db.conn.set_trace_callback(None))
        s.worker.idle()
