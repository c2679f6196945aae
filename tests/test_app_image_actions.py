"""Image-level actions in a real chromium against the real app and store: done with no fruit
(`G`), flag / skip with a reason, comments, the stop before leaving a fruit with only a box,
the signed yaw interval, the export panel's options and pre-annotation's progress."""

from __future__ import annotations

import os
import re

import pytest
import yaml

from dfpe.schema import Box, Fruit, Keypoint, Orientation
from dfpe.yawtext import signed_interval

from .app_harness import ARTIFACTS, app_and_browser, login, wait_for

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1400, "height": 900}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    users = {"ann": "annotator", "boss": "admin"}
    with app_and_browser(tmp_path_factory.mktemp("notes"), users=users) as e:
        yield e


def open_as(env, name: str):
    app = env["app"]
    before = {id(s) for s in app.sessions()}
    page = env["browser"].new_context(viewport=VIEWPORT).new_page()
    login(page, app, name)
    s = wait_for(lambda: next(x for x in app.sessions() if id(x) not in before), what="a new session")
    wait_for(lambda: s.image is not None, what="the first image")
    s.worker.idle()
    return page, s


def panel(s, name: str):
    return next(p for p in s.panels if type(p).__name__ == name)


def field(page, label: str):
    return page.locator(f"xpath=//label[normalize-space(.)='{label}']/ancestor::*[.//input][1]//input").first


def go(s, row) -> None:
    s.run(lambda: s.show(row))
    s.worker.idle()


def keyboard(page, key: str) -> None:
    page.mouse.move(5, 5)
    page.keyboard.press(key)


def test_done_no_fruit_flag_skip_comment_and_U(env):
    page, s = open_as(env, "ann")
    project = env["app"].app.project
    todo = project.page("unlabelled")
    assert len(todo) >= 4, "the sample project has four unlabelled images"
    u1, u2, u3, u4 = todo[:4]
    go(s, u1)
    page.get_by_text("Image notes", exact=True).first.wait_for(timeout=20000)
    # The page binds its hotkeys once it has drawn the GUI; on a loaded machine that can be
    # after the first image: press again until G lands (a second G writes nothing more).
    for _ in range(6):
        keyboard(page, "g")
        try:
            wait_for(lambda: project.is_no_fruit(u1.id, "ann"), timeout=5, what="done, no fruit (G) in the store")
            break
        except AssertionError:
            continue
    assert project.is_no_fruit(u1.id, "ann"), "G never reached the server"
    assert len(project.history(u1.id, "ann")) == 1
    assert project.image(u1.id).state != "unlabelled" and project.head(u1.id, "ann").n_fruits == 0
    notes = panel(s, "ImageStatePanel")
    wait_for(lambda: "done, no fruit" in notes.state.content, what="the panel saying so")
    page.get_by_text("done, no fruit").first.wait_for(timeout=10000)
    keyboard(page, "u")
    wait_for(lambda: s.image.id == u2.id, what="U going on past the image marked done")
    # flag u2 with a reason, in the panel
    field(page, "Reason / comment").fill("lens fogged")
    page.get_by_role("button", name="Flag", exact=True).click()
    wait_for(lambda: [f.reason for f in project.image_flags(u2.id)] == ["lens fogged"], what="the flag")
    wait_for(lambda: "flagged" in notes.state.content, what="the flag shown")
    go(s, u1)
    keyboard(page, "u")
    wait_for(lambda: s.image.id == u3.id, what="U passing the flagged image by")
    field(page, "Reason / comment").fill("too dark for me")
    page.get_by_role("button", name="Skip", exact=True).click()
    wait_for(lambda: [(f.kind, f.owner) for f in project.image_flags(u3.id)] == [("skip", "ann")], what="the skip")
    go(s, u1)
    keyboard(page, "u")
    wait_for(lambda: s.image.id == u4.id, what="U passing my skipped image by")
    field(page, "Reason / comment").fill("two fruits behind the leaf?")
    page.get_by_role("button", name="Comment", exact=True).click()
    page.get_by_text("two fruits behind the leaf?").first.wait_for(timeout=10000)
    note = project.image_notes(u4.id, "comment")[-1]
    assert note.author == "ann" and note.text == "two fruits behind the leaf?"
    acts = [e["action"] for e in project.audit_log(limit=100000) if e["actor"] == "ann"]
    for a in ("no_fruit", "flag", "skip", "comment"):
        assert a in acts, a
    # G on an image with fruits is refused with a message, nothing written
    labelled = project.page("mine", "alice")[0] if project.page("mine", "alice") else None
    if labelled is not None:
        go(s, labelled)
        s.run(lambda: s.commit([Fruit(box=Box(x1=10, y1=10, x2=60, y2=70), orientation=Orientation.front,
                                      stem=Keypoint(x=35, y=12), navel=Keypoint(x=35, y=68))]))
        s.worker.idle()
        n = len(project.history(labelled.id, "ann"))
        keyboard(page, "g")
        page.get_by_text("before marking it done with no fruit").first.wait_for(timeout=10000)
        assert len(project.history(labelled.id, "ann")) == n
    page.screenshot(path=str(ARTIFACTS / "notes_01.png"))
    env["ann"] = (page, s)


def test_a_fruit_with_only_a_box_stops_leaving_once(env):
    page, s = env["ann"]
    project = env["app"].app.project
    row = project.page("all")[5]
    go(s, row)
    w, h = s.image.width, s.image.height
    box_only = Fruit(box=Box(x1=0.1 * w, y1=0.1 * h, x2=0.3 * w, y2=0.4 * h), orientation=Orientation.front)
    s.run(lambda: s.commit([*s.fruits, box_only]))
    s.worker.idle()
    notes = panel(s, "ImageStatePanel")
    wait_for(lambda: "only a box" in notes.warnings.content, what="the warning in the image's notes")
    keyboard(page, "d")
    page.get_by_text("Fruit without keypoints").first.wait_for(timeout=10000)
    s.worker.idle()
    assert s.image.id == row.id, "the first D stays to point the fruit out"
    assert s.selected == len(s.fruits) - 1  # and selects it
    keyboard(page, "d")
    wait_for(lambda: s.image.id != row.id, what="the second D moving on")


def test_pose_text_shows_a_signed_interval_for_a_back_fruit(env):
    page, s = env["ann"]
    project = env["app"].app.project
    go(s, project.page("all")[6])
    w, h = s.image.width, s.image.height
    x, y = 0.4 * w, 0.3 * h
    back = Fruit(box=Box(x1=x, y1=y, x2=x + 120, y2=y + 100), orientation=Orientation.back,
                 stem=Keypoint(x=x + 60, y=y + 20), navel=Keypoint(x=x + 60, y=y + 80, visible=False))
    s.run(lambda: s.commit([back], select=0))
    s.worker.idle()
    loc = page.locator(".dfpe-pose[data-fruit='1']")
    loc.wait_for(timeout=10000)
    text = loc.inner_text()
    m = re.search(r"yaw (−[\d.]+)° \((−?\d+)…(−?\d+)°\)", text)
    assert m, text
    yaw, lo, hi = (float(g.replace("−", "-")) for g in m.groups())
    pose = s.pose
    want = signed_interval(float(pose.yaw_deg[0]), float(pose.yaw_abs_lo_deg[0]), float(pose.yaw_abs_hi_deg[0]))
    assert yaw < 0 and lo <= hi <= 0 and abs(lo - want[0]) <= 0.5 and abs(hi - want[1]) <= 0.5, text
    from app.static_files import read_static

    doc = read_static("help.md")
    assert "`n`" in doc and "silhouette yaw" in doc and "−46…−41°" in doc


def test_export_panel_passes_val_fraction_single_class_and_copy(env):
    old = os.umask(0o022)
    try:
        page, s = open_as(env, "boss")
        project = env["app"].app.project
        ex = panel(s, "ExportPanel")
        button = page.get_by_role("button", name="Export", exact=True)
        if not button.is_visible():
            page.get_by_text("Export", exact=True).first.click()
        ex.out.value = "opts"
        field(page, "Val fraction").fill("0")
        field(page, "Val fraction").press("Tab")
        page.get_by_label("Single class").check()
        page.get_by_label("Copy images").check()
        wait_for(lambda: ex.single_class.value and ex.copy_images.value and ex.val_fraction.value == 0,
                 what="the options reaching the server")
        button.click()
        wait_for(lambda: "exported as yolo" in ex.result.content, timeout=120, what="the export report")
        out = project.root / "exports" / "opts" / "yolo"
        data = yaml.safe_load((out / "data.yaml").read_text())
        assert data["nc"] == 1, data
        train = list((out / "images" / "train").iterdir())
        assert train and not any((out / "images" / "val").iterdir())  # val fraction 0
        assert not any(p.is_symlink() for p in train)  # copied, not linked
        assert oct(out.stat().st_mode & 0o777) == oct(0o755)  # the umask, not mkdtemp's 0o700
    finally:
        os.umask(old)


def test_preannotate_says_loading_then_counts_with_time_left(env, tmp_path):
    import torch

    from dfpe.model.io import save_checkpoint
    from dfpe.model.network import FruitNet, NetConfig

    from app.model_runner import ModelRunner

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, FruitNet(NetConfig()), {"note": "untrained, for the app test"})
    page, s = open_as(env, "boss")
    app = env["app"].app
    old = app.model
    app.model = ModelRunner(str(ckpt))
    seen: list[str] = []
    try:
        pre = panel(s, "PreannotatePanel")
        button = page.get_by_role("button", name="Run on all unlabelled")
        if not button.is_visible():
            page.get_by_text("Pre-annotate", exact=True).first.click()
        total = app.project.image_count("unlabelled")
        button.click()
        page.get_by_text("Model loaded").first.wait_for(timeout=120000)  # the load was announced
        wait_for(lambda: pre._thread is not None and not pre._thread.is_alive(), timeout=300, what="the run")
        seen.append(pre.run_status.content)
        assert re.match(rf"Done: {total} / {total} images in \d+", seen[-1]), seen
    finally:
        app.model = old
    from app.panels.preannotate import progress_text

    assert progress_text(0, 40, 0.0) == "0 / 40 images · estimating time left …"
    assert progress_text(10, 40, 20.0) == "10 / 40 images · 2.0 s each · about 1 min 00 s left"


def test_image_list_pages_sorts_and_opens_on_click(env):
    page, s = open_as(env, "ann")
    project = env["app"].app.project
    gal = panel(s, "GalleryPanel")
    show = page.get_by_role("button", name="Show list")
    if not show.is_visible():
        page.get_by_text("Image list", exact=True).first.click()  # the folder starts collapsed
    show.click()
    wait_for(lambda: gal.grid.content.count("data:image/jpeg;base64,") == 8, what="the first page's thumbnails")
    assert [r.image.id for r in gal.rows] == [r.id for r in project.page(limit=8)]
    # sort by fruits, most first, in the dropdown
    page.locator(f"[id='{gal.sort._impl.uuid}']").click()
    page.get_by_role("option", name="fruits", exact=True).click()
    page.get_by_label("Descending").check()
    want = project.list_images(sort="fruits", descending=True, limit=8)
    wait_for(lambda: [r.image.id for r in gal.rows] == [r.image.id for r in want], what="the list sorted by fruits")
    assert want[0].n_fruits == max(r.n_fruits or 0 for r in project.list_images(limit=1000))
    page.get_by_text("by fruits ↓").first.wait_for(timeout=10000)
    # the next page, then open its third image by clicking its row
    page.get_by_role("button", name="Page ▶").click()
    second = project.list_images(sort="fruits", descending=True, offset=8, limit=8)
    wait_for(lambda: [r.image.id for r in gal.rows] == [r.image.id for r in second], what="page 2")
    target = second[2].image
    page.get_by_role("button", name=f"3 · {target.name}").click()
    wait_for(lambda: s.image.id == target.id, what="the clicked image opening")
    wait_for(lambda: f"data-image='{target.id}' style='display:inline-block;margin:2px;width:112px;vertical-align:top;"
             "outline" in gal.grid.content, what="the open image ringed in the list")
    page.screenshot(path=str(ARTIFACTS / "notes_gallery.png"))


def test_a_blind_pass_is_sent_none_of_the_others_notes(env):
    page, s = open_as(env, "ann")
    project = env["app"].app.project
    row = project.page("all")[7]
    project.add_comment(row.id, "boss", "alice saw three fruits here")
    project.mark_no_fruit(project.page("all")[8].id, "boss", base_revision_id=None)  # boss never labelled it
    notes, gal = panel(s, "ImageStatePanel"), panel(s, "GalleryPanel")
    go(s, row)
    assert "alice saw three fruits here" in notes.comments.content  # outside a blind pass: shown
    rp = panel(s, "ReviewPanel")
    s.run(lambda: rp.set_mode("blind"))
    go(s, row)
    assert "alice saw three fruits here" not in notes.comments.content
    assert "hidden until your blind pass is submitted" in notes.state.content
    go(s, project.page("all")[8])
    assert "boss" not in notes.state.content  # boss's "no fruit" is his work: not shown
    s.run(lambda: gal._page("Show list"))
    s.worker.idle()
    assert "blind pass" in gal.grid.content and " by " not in gal.grid.content
