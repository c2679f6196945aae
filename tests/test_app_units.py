"""The app's parts that need no browser: the view mapping, edits, the worker, hotkeys, the CLI."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from app import edits
from app.actions import ACTIONS, key_text
from app.static_files import read_static
from app.view import CameraState, image_to_screen_px, ray_to_image, screen_ray, screen_to_image, top_down
from app.worker import SerialWorker
from dfpe.schema import Box, Fruit, Keypoint, Orientation

from .app_harness import ROOT, free_port, make_project


def _cam(td, fov=math.radians(20), w=1400, h=900, wxyz=(1.0, 0.0, 0.0, 0.0)) -> CameraState:
    return CameraState(np.asarray(td.position, float), np.asarray(wxyz, float), fov, w, h)


def test_top_down_view_is_one_to_one_and_round_trips():
    td = top_down(960.0, 540.0, 1.0, math.radians(20), 900)
    cam = _cam(td)
    # the look-at pixel sits at the canvas centre, and 100 image px span 100 screen px
    x0, y0 = image_to_screen_px(960, 540, cam)
    x1, y1 = image_to_screen_px(1060, 640, cam)
    assert (x0, y0) == pytest.approx((700, 450), abs=1e-6)
    assert (x1 - x0, y1 - y0) == pytest.approx((100, 100), abs=1e-6)
    for u, v in [(0, 0), (1919.5, 1079.5), (123.25, 987.75)]:
        sx, sy = image_to_screen_px(u, v, cam)
        assert screen_to_image((sx / cam.width, sy / cam.height), cam) == pytest.approx((u, v), abs=1e-6)


def test_orbited_camera_still_maps_through_rays():
    # a camera turned 30° about the image's vertical axis: rays still meet z = 0 where they should
    a = math.radians(30)
    wxyz = (math.cos(a / 2), 0.0, math.sin(a / 2), 0.0)
    cam = CameraState(np.array([-800.0, 300.0, -2000.0]), np.array(wxyz), math.radians(40), 1200, 800)
    for u, v in [(100, 100), (640, 480)]:
        sx, sy = image_to_screen_px(u, v, cam)
        assert screen_to_image((sx / cam.width, sy / cam.height), cam) == pytest.approx((u, v), abs=1e-6)
    o, d = screen_ray((0.5, 0.5), cam)
    assert ray_to_image(tuple(o), tuple(-d)) is None  # pointing away from the image


def _fruit(x=10.0, y=10.0, w=40.0, h=60.0) -> Fruit:
    return Fruit(box=Box(x1=x, y1=y, x2=x + w, y2=y + h), orientation=Orientation.front,
                 stem=Keypoint(x=x + w / 2, y=y + 3), navel=Keypoint(x=x + w / 2, y=y + h - 3))


def test_edits_refuse_impossible_values_and_clamp_to_the_image():
    fr = [_fruit()]
    for bad in (float("nan"), float("inf"), "12"):
        with pytest.raises(ValueError):
            edits.set_keypoint(fr, 0, "stem", bad, 5.0, 100, 100)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        edits.set_keypoint(fr, 3, "stem", 5.0, 5.0, 100, 100)
    with pytest.raises(ValueError):
        edits.set_keypoint(fr, 0, "tail", 5.0, 5.0, 100, 100)  # type: ignore[arg-type]
    moved = edits.set_keypoint(fr, 0, "navel", 500.0, -20.0, 100, 100)[0]
    assert (moved.navel.x, moved.navel.y) == (100.0, 0.0)
    assert edits.box_from_corners((5, 5), (6, 50), 100, 100) is None  # a mis-click, not a fruit
    b = edits.box_from_corners((90, 80), (-30, 200), 100, 100)
    assert b.as_tuple() == (0.0, 80.0, 90.0, 100.0)
    shifted = edits.move_fruit(fr, 0, 1000.0, 0.0, 100, 100)[0]
    assert shifted.box.x2 == 100.0 and shifted.stem.x == pytest.approx(80.0)


def test_edits_toggle_delete_select_adopt_copy():
    fr = [_fruit(), _fruit(x=20, y=20, w=10, h=10)]
    assert edits.toggle_orientation(fr, 0)[0].orientation is Orientation.back
    assert edits.toggle_visible(fr, 1, "navel")[1].navel.visible is False
    assert len(edits.delete(fr, 0)) == 1
    assert edits.fruit_at(fr, 25, 25) == 1  # the inner (smaller) box wins
    assert edits.fruit_at(fr, 500, 500) is None
    prop = _fruit().model_copy(update={"confidence": 0.8})
    mine = edits.adopt(prop, "alice")
    assert mine.annotator == "alice" and mine.provenance.value == "model" and mine.confidence == 0.8
    copied = edits.copy_from([_fruit(x=90, w=40)], "bob", 100, 100)
    assert copied[0].box.x2 == 100.0 and copied[0].annotator == "bob"


def test_worker_runs_in_order_coalesces_and_survives_errors():
    w = SerialWorker("t", max_pending=50)
    seen: list[int] = []
    gate = threading.Event()
    w.post(gate.wait)
    for i in range(20):
        w.post(seen.append, i, key="drag")  # a flood of drag updates: only the newest survives
    w.post(lambda: 1 / 0)  # an exception is logged, the worker carries on
    for i in range(100, 200):
        w.post(seen.append, i)
    assert w.dropped > 0  # beyond max_pending new events are refused, not queued without bound
    gate.set()
    assert w.idle(5.0)
    assert seen[0] == 19 and seen[1:] == sorted(seen[1:])
    w.close()


def test_help_lists_every_hotkey():
    help_md = read_static("help.md")
    assert help_md, "static/help.md is missing"
    for name, act in ACTIONS.items():
        for key, mod in act.keys:
            assert f"`{key_text(key, mod)}`" in help_md, (name, key, mod)


def test_annotate_command_is_registered_and_cheap_to_list():
    out = subprocess.run([sys.executable, "-m", "dfpe.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert "annotate" in out.stdout
    probe = subprocess.run(
        [sys.executable, "-c", "import sys, dfpe.cli; print('viser' in sys.modules)"],
        capture_output=True, text=True, timeout=60,
    )
    assert probe.stdout.strip() == "False", "dfpe.cli must not import viser at start-up"


def test_annotate_serves_with_a_token_and_prints_it(tmp_path):
    project = make_project(tmp_path / "proj")
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "dfpe.cli", "annotate", str(project), "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
    )
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("Open http"):
                break
        text = "".join(lines)
        m = re.search(rf"Open (http://127\.0\.0\.1:{port}/\?token=([A-Za-z0-9_-]{{20,}})) ", text)
        assert m, text
        import urllib.error
        import urllib.request

        with pytest.raises(urllib.error.HTTPError) as e:  # no token: the door is shut
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10)
        assert e.value.code == 401
        opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())
        with opener.open(m.group(1), timeout=10) as r:  # the token opens it (a cookie, then the app)
            assert r.status == 200 and b"<html" in r.read(2000).lower()
    finally:
        proc.terminate()
        proc.communicate(timeout=20)


def test_annotate_refuses_a_public_address_without_accounts(tmp_path):
    project = make_project(tmp_path / "proj")
    r = subprocess.run([sys.executable, "-m", "dfpe.cli", "annotate", str(project), "--port", str(free_port()),
                        "--host", "0.0.0.0"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "no accounts" in r.stderr and "dfpe users add" in r.stderr, r.stderr


def test_annotate_refuses_a_folder_that_is_not_a_project(tmp_path):
    (tmp_path / "empty").mkdir()
    for target in (tmp_path / "missing", tmp_path / "empty"):
        r = subprocess.run([sys.executable, "-m", "dfpe.cli", "annotate", str(target), "--port", str(free_port())],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2, (r.stdout, r.stderr)
        assert str(target) in r.stderr and "error" in r.stderr


def test_export_folder_names_stay_inside(tmp_path):
    from dfpe.errors import DfpeError
    from dfpe.fsutil import inside

    base = tmp_path / "exports"
    base.mkdir()
    assert inside(base, "run1/yolo") == (base / "run1" / "yolo").resolve()
    assert inside(base, "") == base.resolve()
    (base / "link").symlink_to(tmp_path)
    for bad, says in (("/etc", "absolute"), ("../x", "'..'"), ("a/../../x", "'..'"), ("~/x", "absolute"),
                      ("link/x", "symbolic link"), ("a\\\\b", "backslash")):
        with pytest.raises(DfpeError, match=says):
            inside(base, bad)


def test_every_hotkey_does_one_thing_and_help_lists_it():
    """Two branches once both took G (frame fruit, done no fruit): the later binding won silently."""
    import re
    from collections import Counter

    from app.actions import ACTIONS

    keys = Counter((k.lower(), m) for act in ACTIONS.values() for k, m in act.keys)
    assert not [k for k, n in keys.items() if n > 1], keys
    help_rows = re.findall(r"^\| `([^`]+)`", (ROOT / "static" / "help.md").read_text(), re.M)
    assert len(help_rows) == len(set(help_rows)), sorted(k for k, n in Counter(help_rows).items() if n > 1)
    for key, mod in keys:
        if mod is None and len(key) == 1:
            assert any(key.upper() == r.split(" ")[0].upper() for r in help_rows), f"{key} is not in static/help.md"


def test_a_preview_is_the_photo_at_960_px_averaged_and_only_for_larger_photos():
    from app.images import PREVIEW_ABOVE, PREVIEW_SIDE, preview_of

    rgb = np.zeros((1080, 1920, 3), np.uint8)
    rgb[:, ::2] = 255  # 1-px columns: an area average makes them the mid grey
    small = preview_of(rgb)
    assert small is not None and small.shape == (540, 960, 3) and small.dtype == np.uint8
    assert np.abs(small.astype(int) - 128).max() <= 1
    tall = preview_of(np.zeros((3000, 1000, 3), np.uint8))
    assert tall is not None and tall.shape == (PREVIEW_SIDE, 320, 3)
    assert preview_of(np.zeros((640, 640, 3), np.uint8)) is None
    assert preview_of(np.zeros((int(PREVIEW_ABOVE * PREVIEW_SIDE), 800, 3), np.uint8)) is None


def test_the_open_dispute_queue_is_read_once_a_second_for_every_tab(tmp_path):
    """Every image switch redrew the disputes panel's queue: three statements per switch per
    tab (three round trips on PostgreSQL). The app shares one read for a second; a change
    the tab made itself (or its Refresh button) reads afresh."""
    from tests.app_harness import AppUnderTest

    a = AppUnderTest(make_project(tmp_path / "proj"))
    try:
        app = a.app
        reads = []
        real = app.project.disputes
        app.project.disputes = lambda *args, **kw: reads.append(1) or real(*args, **kw)
        first = app.open_disputes(100, 100)
        assert app.open_disputes(100, 100) is first and len(reads) == 1  # a second tab, an image later
        assert app.open_disputes(100, 100, fresh=True) is not first and len(reads) == 2
        assert app.open_disputes(50, 100) and len(reads) == 3  # another question is no cached answer
        time.sleep(0.25)
        app.open_disputes(50, 100, max_age=0.2)
        assert len(reads) == 4  # older than max_age: read again
        rows, breakdown = app.open_disputes(100, 100)
        assert rows == app.project.disputes("open", limit=100) and breakdown == app.project.dispute_breakdown("open", 100)
    finally:
        a.stop()
