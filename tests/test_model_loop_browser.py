"""The model loop in a real chromium: pick a registered model, a broken one leaves the
previous in place, train on the project from the app and make the result the model, walk
the uncertainty ranking with its hotkey."""

from __future__ import annotations

from pathlib import Path

import pytest

from dfpe.model.io import DEFAULT_WEIGHTS

from .app_harness import ARTIFACTS, app_and_browser, wait_for
from .test_app_browser import VIEWPORT, open_as

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with app_and_browser(tmp_path_factory.mktemp("loop"), users={"tester": "admin", "annie": "annotator"}) as e:
        project = e["app"].app.project
        project.register_model("copy", DEFAULT_WEIGHTS, "dfpe")
        broken = tmp_path_factory.mktemp("bad") / "broken.pt"
        broken.write_bytes(b"\x00not a checkpoint")
        project.register_model("broken", broken, "dfpe")
        project.register_model("yolo", Path(__file__).parent / "fixtures" / "yolo" / "dfpe_pose.onnx", "yolo-onnx")
        page, s = open_as(e, "tester")
        e.update(page=page, s=s)
        yield e


def panel(s, name: str):
    return next(p for p in s.panels if type(p).__name__ == name)


def open_folder(page, title: str, probe: str) -> None:
    if not page.get_by_text(probe, exact=True).first.is_visible():
        page.get_by_text(title, exact=True).first.click()


def choose(page, handle, option: str) -> None:
    page.locator(f"[id='{handle._impl.uuid}']").click()
    page.get_by_role("option", name=option, exact=True).click()


def using(env, model: str, shown: str):
    """The admin's tab with ``model`` picked in the Pre-annotate panel, its notice showing ``shown``."""
    page, s = env["page"], env["s"]
    app = env["app"].app
    pre = panel(s, "PreannotatePanel")
    open_folder(page, "Pre-annotate", "Run model on this image")
    choose(page, pre.picker, model)
    wait_for(lambda: app.model.model == model and shown in pre.notice.content, timeout=60, what=f"model {model!r} in use")
    return page, s, app, pre


def test_pick_a_registered_model_and_a_broken_one_keeps_the_previous(env):
    page, s = env["page"], env["s"]
    app = env["app"].app
    pre = panel(s, "PreannotatePanel")
    open_folder(page, "Pre-annotate", "Run model on this image")
    assert {"default", "default-v1", "copy", "broken"} <= set(pre.picker.options)
    assert "orchard" not in pre.picker.options  # an alias of default, not a second entry
    choose(page, pre.picker, "copy")
    wait_for(lambda: app.model.model == "copy" and app.model.status() is None, timeout=60, what="model 'copy' in use")
    page.get_by_role("button", name="Run model on this image").click()
    wait_for(lambda: [p.model_name for p in app.project.proposals(s.image.id)] == ["copy"], timeout=120,
             what="proposals recorded under the model's name")
    choose(page, pre.picker, "broken")
    wait_for(lambda: pre.picker.value == "copy", timeout=60, what="the picker back on the model still in use")
    assert app.model.model == "copy" and app.model.status() is None
    page.get_by_text("Model not changed").first.wait_for(timeout=10_000)
    page.screenshot(path=str(ARTIFACTS / "loop_01_picker.png"))


def test_an_admin_turns_the_fruit_verifier_off_and_on(env):
    """The checkbox reopens the model for everybody; with the verifier off the same image's
    proposals keep the detector's own confidences."""
    page, s, app, pre = using(env, "default", "fruit verifier")

    def run_here() -> list:
        before = {p.id for p in app.project.proposals(s.image.id)}
        page.get_by_role("button", name="Run model on this image").click()
        wait_for(lambda: {p.id for p in app.project.proposals(s.image.id)} - before, timeout=120, what="new proposals")
        return max(app.project.proposals(s.image.id), key=lambda p: p.id).fruits

    judged = run_here()
    page.get_by_text("Fruit verifier", exact=True).first.click()
    wait_for(lambda: app.model.verify is False and "fruit verifier" not in pre.notice.content, timeout=60,
             what="the verifier off, said in the notice")
    plain = run_here()
    assert sorted(f.confidence for f in judged) != sorted(f.confidence for f in plain)
    page.get_by_text("Fruit verifier", exact=True).first.click()
    wait_for(lambda: app.model.verify is True and "fruit verifier" in pre.notice.content, timeout=60, what="back on")


def test_a_users_yolo_onnx_model_pre_annotates_in_the_app(env):
    page, s, app, pre = using(env, "yolo", "YOLO-pose ONNX")
    s.run(lambda: s.step(1))
    s.worker.idle()
    page.get_by_role("button", name="Run model on this image").click()
    wait_for(lambda: [p.model_name for p in app.project.proposals(s.image.id)] == ["yolo"], timeout=120,
             what="YOLO proposals stored")
    fruits = app.project.proposals(s.image.id)[0].fruits
    assert fruits and all(f.annotator == "yolo" and f.confidence is not None for f in fruits)
    page.screenshot(path=str(ARTIFACTS / "loop_01b_yolo.png"))
    choose(page, pre.picker, "copy")
    wait_for(lambda: app.model.model == "copy", timeout=60, what="back to model 'copy'")


def test_train_from_the_app_then_use_the_new_model(env):
    page, s = env["page"], env["s"]
    app = env["app"].app
    tr = panel(s, "TrainPanel")
    open_folder(page, "Train", "Train on this project")
    s.run(lambda: (setattr(tr.name, "value", "from-app"), setattr(tr.minutes, "value", 1)))
    s.worker.idle()
    page.get_by_role("button", name="Train on this project").click()
    # a fresh process imports torch first: on a cold page cache (a new venv) that alone takes seconds
    wait_for(lambda: app.training.state.status == "running", timeout=90, what="training started")
    wait_for(lambda: "Training `from-app`" in tr.status.content and tr.bar.visible, timeout=60, what="progress shown")
    page.screenshot(path=str(ARTIFACTS / "loop_02_training.png"))
    wait_for(lambda: app.training.state.status != "running", timeout=300, what="training to finish")
    assert app.training.state.status == "finished", app.training.state.error
    assert app.project.model("from-app") is not None
    wait_for(lambda: "| box recall |" in tr.result.content and tr.use.visible, timeout=30, what="before/after figures")
    page.get_by_role("button", name="Use this model for pre-annotation").click()
    wait_for(lambda: app.model.model == "from-app", timeout=60, what="the new model in use")
    pre = panel(s, "PreannotatePanel")
    wait_for(lambda: pre.picker.value == "from-app", what="every picker following the switch")
    page.screenshot(path=str(ARTIFACTS / "loop_03_trained.png"))


def test_cancel_from_the_app_registers_nothing(env):
    page, s = env["page"], env["s"]
    app = env["app"].app
    tr = panel(s, "TrainPanel")
    open_folder(page, "Train", "Train on this project")
    s.run(lambda: (setattr(tr.name, "value", "to-cancel"), setattr(tr.minutes, "value", 5)))
    s.worker.idle()
    page.get_by_role("button", name="Train on this project").click()
    wait_for(lambda: app.training.state.last.get("stage") in ("detector", "refiner"), timeout=120, what="training under way")
    page.get_by_role("button", name="Cancel training").click()
    wait_for(lambda: app.training.state.status == "cancelled" and "cancelled" in tr.status.content, timeout=60,
             what="cancelled")
    assert app.project.model("to-cancel") is None


def test_rank_then_walk_the_most_doubtful_images_with_m(env):
    page, s = env["page"], env["s"]
    app = env["app"].app
    pre = panel(s, "PreannotatePanel")
    open_folder(page, "Pre-annotate", "Run model on this image")
    page.get_by_role("button", name="Rank images (uncertainty, label QC)").click()
    name = app.model.name
    total = app.project.image_count()
    wait_for(lambda: pre._thread is not None and not pre._thread.is_alive() and pre.last_rank is not None, timeout=300,
             what="the ranking pass")
    assert "error" not in pre.last_rank and pre.last_rank["model"] == name, pre.last_rank
    ranked = app.project.image_scores("uncertainty", name, state="unlabelled")
    assert len(ranked) == app.project.image_count("unlabelled") == pre.last_rank["uncertainty"], pre.last_rank
    assert len(app.project.image_scores("qc", name, limit=1000)) \
        == total - len(ranked)
    want = [r for r in ranked if r.image_id != s.image.id][:2]  # the walk skips the image on screen
    seen = []
    for expect in want:
        page.keyboard.press("m")
        wait_for(lambda e=expect: s.image is not None and s.image.id == e.image_id, what=f"image {expect.image_id} (M)")
        seen.append(s.image.id)
    assert seen == [r.image_id for r in want], "M walks the unlabelled images from the most doubtful"


def test_an_annotator_can_neither_switch_the_model_nor_train(env):
    app = env["app"].app
    page, s = open_as(env, "annie")
    try:
        pre, tr = panel(s, "PreannotatePanel"), panel(s, "TrainPanel")
        before = app.model.model
        open_folder(page, "Pre-annotate", "Run model on this image")
        choose(page, pre.picker, "default" if before != "default" else "copy")
        page.get_by_text("needs the admin role").first.wait_for(timeout=15_000)
        wait_for(lambda: pre.picker.value == before, what="the picker put back")
        assert app.model.model == before
        page.get_by_text("Fruit verifier", exact=True).first.click()
        page.get_by_text("turning the fruit verifier on or off needs the admin role").first.wait_for(timeout=15_000)
        wait_for(lambda: pre.verify.value is True, what="the checkbox put back")
        assert app.model.verify is True
        open_folder(page, "Train", "Train on this project")
        page.get_by_role("button", name="Train on this project").click()
        wait_for(lambda: page.get_by_text("training a model needs the admin role").first.is_visible(), what="refusal")
        assert app.training.state.status != "running"
    finally:
        page.context.close()
