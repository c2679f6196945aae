"""Review in a real chromium: browser contexts of their own, each logged in to its account,
on the same image at the same time. A reviewer disputes an occluded navel, the dispute
appears in another reviewer's queue (not in the annotator's; the parties cannot settle it),
that reviewer resolves it, and the YOLO export holds the consensus."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.view import image_to_screen
from dfpe.formats.yolo import parse_yolo_labels
from dfpe.store import CONSENSUS

from .app_harness import ARTIFACTS, app_and_browser, login, wait_for

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1400, "height": 900}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    users = {"alice": "annotator", "bob": "reviewer", "carol": "annotator", "dave": "annotator", "rita": "reviewer"}
    with app_and_browser(tmp_path_factory.mktemp("review"), users=users) as e:
        yield e


def shot(page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"review_{name}.png"))


def field(page, label: str):
    return page.locator(f"xpath=//label[normalize-space(.)='{label}']/ancestor::*[.//input][1]//input").first


def open_as(env, name: str):
    """A page in a browser context of its own, signed in as ``name``."""
    app = env["app"]
    before = {id(s) for s in app.sessions()}
    page = env["browser"].new_context(viewport=VIEWPORT).new_page()
    login(page, app, name)
    session = wait_for(lambda: next(s for s in app.sessions() if id(s) not in before), what="a new session")
    wait_for(lambda: session.image is not None, what="the first image")
    assert session.annotator == name == session.identity.user
    session.worker.idle()
    return page, session


def canvas_box(page) -> dict:
    boxes = [c.bounding_box() for c in page.locator("canvas").all()]
    return max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])


def to_page(page, session, u: float, v: float) -> tuple[float, float]:
    """Page (CSS) pixel of image pixel (u, v). The camera reports the canvas in *rendered*
    pixels, which viser's adaptive resolution lowers while the browser is busy (after a
    dispute's framing: 1225 of 1400 px, so a drag landed 12 % short), so go through
    normalised screen coordinates and the canvas's CSS box."""
    box = canvas_box(page)
    sx, sy = image_to_screen(u, v, session.camera())
    return box["x"] + sx * box["width"], box["y"] + sy * box["height"]


def settle(session, still: float = 0.5) -> None:
    """Wait until the browser's camera, as the server hears it, has stopped moving."""
    import time

    last, since = None, time.monotonic()
    deadline = since + 20
    while time.monotonic() < deadline:
        cam = session.camera()
        now = (tuple(round(float(x), 3) for x in cam.position), cam.width, cam.height)
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= still:
            return
        time.sleep(0.05)
    raise AssertionError("the camera never settled")


def drag(page, a, b, steps: int = 12) -> None:
    page.mouse.move(*a)
    page.mouse.down()
    page.mouse.move(a[0] + (b[0] - a[0]) * 0.1, a[1] + (b[1] - a[1]) * 0.1, steps=3)
    page.mouse.move(*b, steps=steps)
    page.mouse.up()


def expand(page, folder: str, button: str) -> None:
    b = page.get_by_role("button", name=button, exact=True)
    if not b.is_visible():
        page.get_by_text(folder, exact=True).first.click()
    wait_for(b.is_visible, what=f"the {folder} panel open")


def panel(session, name: str):
    return next(p for p in session.panels if type(p).__name__ == name)


def test_reviewer_disputes_an_occluded_navel_and_the_consensus_is_exported(env, tmp_path):
    project = env["app"].app.project
    alice_page, alice = open_as(env, "alice")
    bob_page, bob = open_as(env, "bob")
    assert alice.image.id == bob.image.id  # the same image, both open at once
    img = alice.image
    w, h = img.width, img.height

    # alice labels a fruit through her browser: box, stem, navel, navel occluded
    box = (0.35 * w, 0.30 * h, 0.55 * w, 0.70 * h)
    stem, navel = (0.45 * w, 0.33 * h), (0.46 * w, 0.66 * h)
    drag(alice_page, to_page(alice_page, alice, box[0], box[1]), to_page(alice_page, alice, box[2], box[3]))
    wait_for(lambda: alice.tool == "stem", what="alice's box")
    alice_page.mouse.click(*to_page(alice_page, alice, *stem))
    wait_for(lambda: alice.tool == "navel", what="alice's stem")
    alice_page.mouse.click(*to_page(alice_page, alice, *navel))
    rev = wait_for(lambda: (r := project.head(img.id, "alice")) and r.fruits[-1].navel is not None and r,
                   what="alice's navel in the store")
    # Through the client's own queue, as a browser event would: the click's redraw may still be running.
    alice.run(lambda: alice.select(len(rev.fruits) - 1))
    alice.worker.idle()
    alice_page.get_by_role("button", name="Navel visible/occluded (2)").click()
    rev = wait_for(lambda: (r := project.head(img.id, "alice")) and not r.fruits[-1].navel.visible and r,
                   what="alice's navel marked occluded")
    k = len(rev.fruits) - 1
    a_navel = rev.fruits[k].navel
    shot(alice_page, "01_alice_labelled")

    # bob cross-verifies alice's work in his own browser, on the same image
    expand(bob_page, "Second pass", "Cross-verify")
    bob_page.get_by_role("button", name="Cross-verify", exact=True).click()
    rp = panel(bob, "ReviewPanel")
    wait_for(lambda: rp.mode == "cross-verify" and rp.rev is not None and rp.rev.id == rev.id, what="bob reviewing alice")
    bob.run(lambda: (setattr(rp, "k", k), rp.editor.start(rp._fruit()), rp._redraw()))
    bob.worker.idle()
    target = (a_navel.x + 15.0, a_navel.y)
    bob_page.get_by_role("button", name="Place navel (then click)").click()
    wait_for(lambda: rp.editor.armed == "navel", what="placing armed")
    bob_page.mouse.click(*to_page(bob_page, bob, *target))
    wait_for(lambda: rp.editor.changed, what="bob's proposal")
    moved = rp.editor.proposal.navel
    assert abs(moved.x - target[0]) <= 1.0 and abs(moved.y - target[1]) <= 1.0 and not moved.visible
    field(bob_page, "Comment").fill("the navel shows through the leaves further right")
    bob.worker.idle()
    shot(bob_page, "02_bob_proposal")
    bob_page.get_by_role("button", name="Dispute (with the draft)").click()
    d = wait_for(lambda: project.disputes("open"), what="the dispute in the store")[0]
    assert d.cause == "occluded_keypoint_position" and d.priority >= 100
    assert d.detail["comment"] == "the navel shows through the leaves further right"
    assert d.detail["b_annotator"] == "bob" and d.detail["a_index"] == k
    assert project.image(img.id).state == "disputed"

    # not in alice's queue (an annotator), and neither party may settle it
    dpa = panel(alice, "DisputesPanel")
    alice.run(dpa.refresh_queue)
    alice.worker.idle()
    assert dpa._rows == [] and "reviewers" in dpa.summary.content
    dpb = panel(bob, "DisputesPanel")
    bob.run(lambda: (dpb.open(d.id), setattr(dpb.comment, "value", "mine is right"), dpb.settle("b")))
    bob.worker.idle()
    assert project.dispute(d.id).status == "open" and project.head(img.id, CONSENSUS) is None
    bob.run(dpb.deactivate)
    bob.run(lambda: rp.set_mode("cross-verify"))  # opening the dispute had closed his cross-verification
    wait_for(lambda: rp.mode == "cross-verify" and rp.rev is not None and rp.rev.id == rev.id, what="bob back at it")

    # it appears in rita's queue (another reviewer)
    rita_page, rita = open_as(env, "rita")
    expand(rita_page, "Disputes", "Refresh queue")
    rita_page.get_by_role("button", name="Refresh queue").click()
    dp = panel(rita, "DisputesPanel")
    wait_for(lambda: dp._rows and dp._rows[0].id == d.id, what="the dispute at the head of rita's queue")
    rita_page.get_by_role("button", name="Next dispute").click()
    wait_for(lambda: dp.active and dp.current is not None and dp.current.id == d.id, what="the dispute opened")
    wait_for(lambda: rita_page.get_by_text(f"Dispute #{d.id}").first.is_visible(), what="the dispute shown")
    assert d.detail["keypoints"]["navel"]["distance_px"] == pytest.approx(15.0, abs=1.0)  # a click is ±1 px
    assert "px apart" in dp.detail.content and "occluded" in dp.detail.content
    shot(rita_page, "03_dispute_queue")
    field(rita_page, "Why (comment)").fill("agreed: the leaf hides it, bob's position fits the stem axis")
    rita.worker.idle()
    rita_page.get_by_role("button", name="Take B", exact=True).click()
    cons = wait_for(lambda: project.head(img.id, CONSENSUS), what="the consensus revision")
    assert cons.author == "rita" and "bob's position" in cons.comment
    row = [e for e in project.audit_log(img.id) if e["action"] == "dispute_resolve"][-1]
    assert row["actor"] == "rita" and row["session"].startswith(rita.identity.sid) and row["peer"].startswith("127.0.0.1:")
    assert project.dispute(d.id).status == "resolved"
    got = cons.fruits[k].navel
    assert (got.x, got.y, got.visible) == (moved.x, moved.y, False)
    shot(rita_page, "04_resolved")
    rita_page.context.close()

    # exports default to consensus
    out = tmp_path / "yolo"
    project.export("yolo", out, progress=False)
    (label,) = list(out.glob(f"labels/*/{Path(img.path).stem}.txt"))
    fruits = parse_yolo_labels(label.read_text(), w, h, label)
    assert fruits[k].navel.x == pytest.approx(moved.x, abs=0.01) and not fruits[k].navel.visible
    assert fruits[k].navel.x != pytest.approx(a_navel.x, abs=1.0)

    # bob goes on: "not a fruit" for alice's first fruit, then a fruit she missed (drag + clicks)
    bob.run(lambda: (setattr(rp, "k", 0), rp.editor.start(rp._fruit()), rp._redraw()))
    bob.worker.idle()
    bob_page.get_by_role("button", name="Not a fruit (remove)").first.click()
    wait_for(lambda: rp.editor.removed, what="the removal draft")
    field(bob_page, "Comment").fill("a flower bud, not a fruit")
    bob.worker.idle()
    bob_page.get_by_role("button", name="Dispute (with the draft)").click()
    gone = wait_for(lambda: [x for x in project.disputes("open") if x.detail.get("only_in") == "a"], what="removal dispute")[0]
    assert gone.cause == "missed_fruit" and gone.detail["a_index"] == 0 and gone.detail["b_fruit"] is None
    bob_page.get_by_role("button", name="Draw a missed fruit (then drag)").first.click()
    wait_for(lambda: rp.editor.armed == "box", what="box drawing armed")
    nb = (0.05 * w, 0.80 * h, 0.15 * w, 0.95 * h)
    # bob's view is still framed on the dispute he opened (the missed fruit is off screen):
    # back to the whole photo, as V does, before dragging there
    bob.run(bob.reset_view)
    bob.worker.idle()
    settle(bob)
    drag(bob_page, to_page(bob_page, bob, nb[0], nb[1]), to_page(bob_page, bob, nb[2], nb[3]))
    wait_for(lambda: rp.editor.fruit is not None and rp.editor.base is None and rp.editor.armed == "stem", what="new box")
    bob_page.mouse.click(*to_page(bob_page, bob, 0.10 * w, 0.82 * h))
    wait_for(lambda: rp.editor.fruit.stem is not None, what="its stem")
    bob_page.get_by_role("button", name="Place navel (then click)").first.click()
    wait_for(lambda: rp.editor.armed == "navel", what="navel armed")
    bob_page.mouse.click(*to_page(bob_page, bob, 0.10 * w, 0.93 * h))
    wait_for(lambda: rp.editor.fruit.navel is not None, what="its navel")
    field(bob_page, "Comment").fill("one more fruit behind the stem")
    bob.worker.idle()
    bob_page.get_by_role("button", name="Dispute (with the draft)").click()
    added = wait_for(lambda: [x for x in project.disputes("open") if x.detail.get("only_in") == "b"], what="missed fruit")[0]
    nf = added.detail["b_fruit"]
    assert abs(nf["box"]["x1"] - nb[0]) <= 1.5 and abs(nf["box"]["y2"] - nb[3]) <= 1.5
    assert nf["stem"] is not None and nf["navel"] is not None
    shot(bob_page, "04b_missed_fruit")
    bob_page.context.close()
    alice_page.context.close()


def _label_fruit(page, s, project, name: str, box, stem, navel) -> None:
    n0 = len(s.fruits)
    s.run(lambda: s.interaction.set_tool("box"))
    s.worker.idle()
    drag(page, to_page(page, s, box[0], box[1]), to_page(page, s, box[2], box[3]))
    wait_for(lambda: s.tool == "stem", what=f"{name}'s box")
    page.mouse.click(*to_page(page, s, *stem))
    wait_for(lambda: s.tool == "navel", what=f"{name}'s stem")
    page.mouse.click(*to_page(page, s, *navel))
    wait_for(lambda: (r := project.head(s.image.id, name)) and len(r.fruits) == n0 + 1 and r.fruits[-1].navel,
             what=f"{name}'s navel")


def _go_to(page, s, name: str) -> None:
    field(page, "Jump to").fill(name)
    page.get_by_role("button", name="Go", exact=True).click()
    wait_for(lambda: s.image is not None and name in s.image.path, what=f"image {name}")
    s.worker.idle()


def test_blind_pass_submit_edit_resolution_and_agreement_panel(env):
    project = env["app"].app.project
    image = next(r for r in project.page("unlabelled"))  # nobody has labelled it
    stem_name = Path(image.path).stem
    carol_page, carol = open_as(env, "carol")
    dave_page, dave = open_as(env, "dave")
    _go_to(carol_page, carol, stem_name)
    _go_to(dave_page, dave, stem_name)
    w, h = image.width, image.height
    box, stem, navel = (0.30 * w, 0.30 * h, 0.50 * w, 0.65 * h), (0.40 * w, 0.33 * h), (0.41 * w, 0.62 * h)
    _label_fruit(carol_page, carol, project, "carol", box, stem, navel)

    # dave labels blind: he does not see carol's fruit
    expand(dave_page, "Second pass", "Blind")
    dave_page.get_by_role("button", name="Blind", exact=True).click()
    rp = panel(dave, "ReviewPanel")
    wait_for(lambda: rp.mode == "blind" and "hidden" in rp.info.content, what="blind mode, carol's work hidden")
    assert dave.fruits == [] and dave.client.scene.get_handle_by_name("/review/cross/v0/box") is None
    _label_fruit(dave_page, dave, project, "dave", box, stem, navel)
    dave.run(lambda: dave.select(0))
    dave.worker.idle()
    dave_page.mouse.move(5, 5)
    dave_page.keyboard.press("f")  # dave calls it a back view
    wait_for(lambda: project.head(image.id, "dave").fruits[0].orientation.value == "back", what="dave's flip")
    dave_page.get_by_role("button", name="Submit for comparison").click()
    d = wait_for(lambda: project.disputes("open", image_id=image.id), what="the blind comparison's dispute")[0]
    assert d.cause == "orientation" and d.detail["mode"] == "blind"
    assert (d.detail["a_annotator"], d.detail["b_annotator"]) == ("carol", "dave")
    shot(dave_page, "05_blind_submitted")

    # rita (a reviewer, no party to it) settles it with an edit: carol's fruit, navel marked occluded
    rita_page, rita = open_as(env, "rita")
    expand(rita_page, "Disputes", "Refresh queue")
    dp = panel(rita, "DisputesPanel")
    rita.run(lambda: dp.open(d.id))
    wait_for(lambda: dp.active and dp.current.id == d.id, what="rita's dispute view")
    rita_page.get_by_role("button", name="Edit, starting from A").click()
    wait_for(lambda: dp.editor.base is not None, what="the edit started")
    rita_page.get_by_role("button", name="Navel visible ⇄ occluded").last.click()
    wait_for(lambda: dp.editor.changed, what="the edited navel")
    field(rita_page, "Why (comment)").fill("front view; the navel is behind a leaf")
    rita.worker.idle()
    shot(rita_page, "06_edit")
    rita_page.get_by_role("button", name="Resolve with the edit").click()
    cons = wait_for(lambda: project.head(image.id, "consensus"), what="the consensus of the edit")
    (f,) = cons.fruits
    assert f.orientation.value == "front" and not f.navel.visible and cons.author == "rita"
    assert project.image(image.id).state == "done"

    # the agreement panel renders the project's summary with its plots
    expand(carol_page, "Agreement", "Compute agreement")
    carol_page.get_by_role("button", name="Compute agreement").click()
    ap = panel(carol, "AgreementPanel")
    wait_for(lambda: ap.summary is not None and ap.images, timeout=60, what="the agreement summary")
    assert "carol vs dave (blind)" in ap.text.content and "alice vs bob (cross)" in ap.text.content
    wait_for(lambda: carol_page.locator("img").count() >= 2, what="the plots in the page")
    shot(carol_page, "07_agreement")
    carol_page.context.close()
    dave_page.context.close()
    rita_page.context.close()
