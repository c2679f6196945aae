"""Next image in a real chromium: the canvas settles on the right photo, at full resolution,
with the cheap texture (app/client_js.py: opaque plane, no mipmaps unless the texture is far
larger than the canvas), image after image.

Pixels are read from screenshots (artifacts/app/next_*.png) at image points mapped through
the server's view of the browser's camera; the texture's own settings from
``window.__dfpe.photos``, which the page-side hook fills in as it tunes each texture.
"""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from app.client_js import MIPMAPS_ABOVE

from .app_harness import ARTIFACTS, harness, wait_for
from .test_app_browser import canvas_box, clear_notifications, field, open_as, to_page

pytestmark = pytest.mark.browser

W, H = 1920, 1080
GRID = (4, 3)  # flat colour blocks of 480×360 px, one colour set per photo
STRIPES = (slice(500, 560), slice(900, 1020))  # 1-px black/white columns: grey if downscaled


def _photo(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    colours = rng.integers(20, 236, (GRID[1], GRID[0], 3)).astype(np.uint8)
    img = np.repeat(np.repeat(colours, H // GRID[1], axis=0), W // GRID[0], axis=1)
    img[STRIPES] = 0
    img[STRIPES[0], STRIPES[1].start:STRIPES[1].stop:2] = 255
    return np.ascontiguousarray(img)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    import cv2

    with harness(tmp_path_factory.mktemp("next"), {"stepper": "admin"}) as e:
        folder = e["project"] / "images" / "next"
        folder.mkdir(parents=True, exist_ok=True)
        e["photos"] = {}
        for i in range(3):
            rgb = _photo(1600 + i)
            assert cv2.imwrite(str(folder / f"next_{i}.png"), rgb[:, :, ::-1])
            e["photos"][f"next_{i}.png"] = rgb
        wide = np.full((1200, 3000, 3), 90, np.uint8)  # over MIPMAPS_ABOVE × the canvas, under the texture limit
        assert cv2.imwrite(str(folder / "next_wide.png"), wide)
        e["app"].app.project.add_images([folder], progress=False)
        e["page"], e["s"] = open_as(e, "stepper")
        e["page"].wait_for_function("() => !!(window.__dfpe && window.__dfpe.photoHook)", timeout=20000)
        yield e


def shot(page, name: str) -> np.ndarray:
    from PIL import Image

    png = page.screenshot(path=str(ARTIFACTS / f"next_{name}.png"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def jump(env, name: str) -> None:
    page, s = env["page"], env["s"]
    clear_notifications(page)
    box = field(page, "Jump to")
    box.fill(name)
    box.press("Enter")
    wait_for(lambda: s.image is not None and s.image.name == name, what=name)
    s.worker.idle()


def photo_state(page, s, not_uuid: str | None = None) -> dict:
    """The photo node's texture once the page has drawn one of the shown image's size (and,
    with ``not_uuid``, one other than that texture)."""
    w, h = s.image.width, s.image.height

    def ready() -> dict | None:
        p = page.evaluate("() => window.__dfpe.photos['/image'] || null")
        return p if p and (p["width"], p["height"]) == (w, h) and p["uuid"] != not_uuid else None

    return wait_for(ready, what="the photo's texture")


def current_uuid(page) -> str | None:
    return page.evaluate("() => (window.__dfpe.photos['/image'] || {}).uuid || null")


def block_colours_on_screen(page, s, img: np.ndarray) -> np.ndarray:
    """|screen − photo| at each colour block's centre (9×9 px means), once the canvas is still."""
    time.sleep(0.6)
    page.mouse.move(5, 5)
    screen = shot(page, s.image.name.removesuffix(".png"))
    box = canvas_box(page)
    errs = []
    bw, bh = W // GRID[0], H // GRID[1]
    for r in range(GRID[1]):
        for c in range(GRID[0]):
            u, v = (c + 0.5) * bw, (r + 0.5) * bh
            x, y = (int(round(t)) for t in to_page(page, s, u, v))
            # inside the canvas, left of the control panel that floats over its right side
            if not (box["x"] + 5 < x < box["x"] + box["width"] - 450 and box["y"] + 5 < y < box["y"] + box["height"] - 5):
                continue
            errs.append(np.abs(screen[y - 4:y + 5, x - 4:x + 5].reshape(-1, 3).mean(0)
                               - img[int(v), int(u)].astype(float)).max())
    assert len(errs) >= 4, "too few colour blocks on screen"
    return np.array(errs)


def test_next_image_settles_on_the_right_photo_with_the_cheap_texture(env):
    page, s = env["page"], env["s"]
    jump(env, "next_0.png")
    seen = {}
    for step in range(2):
        before, old = s.image.name, current_uuid(page)
        shown = page.evaluate("() => window.__dfpe.early.shown")
        page.mouse.move(5, 5)
        page.keyboard.press("d")
        wait_for(lambda: s.image is not None and s.image.name != before, what="the next image")
        s.worker.idle()
        name = s.image.name
        assert name in env["photos"], name  # the photos were added last, in order
        state = photo_state(page, s, not_uuid=old)
        # the texture is the full-resolution photo the server sent, opaque, without mipmaps
        assert (state["width"], state["height"]) == (W, H)
        assert state["mipmaps"] is False and state["transparent"] is False, state
        assert state["uuid"] not in seen.values(), "a new texture for a new photo"
        # the bytes were decoded as they arrived, and that bitmap is what the texture ends up holding
        wait_for(lambda: page.evaluate("() => window.__dfpe.early.shown") > shown, what="the early decode shown")
        wait_for(lambda: page.evaluate("() => window.__dfpe.photos['/image'].bitmap"), what="the bitmap on the texture")
        errs = block_colours_on_screen(page, s, env["photos"][name])
        assert errs.max() < 14, (name, errs)  # this photo's colours ...
        other = next(v for k, v in env["photos"].items() if k != name)
        assert block_colours_on_screen(page, s, other).max() > 30  # ... not another one's


def test_quick_presses_settle_on_the_last_photo(env):
    page, s = env["page"], env["s"]
    jump(env, "next_0.png")
    photo_state(page, s)
    page.mouse.move(5, 5)
    page.keyboard.press("d")
    page.keyboard.press("d")  # before the first photo's bytes are even decoded
    wait_for(lambda: s.image is not None and s.image.name == "next_2.png", what="two images on")
    s.worker.idle()
    time.sleep(1.0)
    state = photo_state(page, s)
    assert (state["width"], state["height"]) == (W, H)
    assert block_colours_on_screen(page, s, env["photos"]["next_2.png"]).max() < 14
    assert block_colours_on_screen(page, s, env["photos"]["next_1.png"]).max() > 30


def test_zoomed_in_the_photo_shows_its_real_pixels(env):
    page, s = env["page"], env["s"]
    jump(env, "next_1.png")
    photo_state(page, s)
    (y0, y1), (x0, x1) = (STRIPES[0].start, STRIPES[0].stop), (STRIPES[1].start, STRIPES[1].stop)
    s.run(lambda: s.frame_box((float(x0), float(y0), float(x1), float(y1))))
    s.worker.idle()
    time.sleep(1.0)
    page.mouse.move(5, 5)
    img = shot(page, "zoomed_stripes")
    cx, cy = (int(round(c)) for c in to_page(page, s, (x0 + x1) / 2, (y0 + y1) / 2))
    (ax, _), (bx, _) = to_page(page, s, x0 + 20, 0), to_page(page, s, x1 - 20, 0)
    row = img[cy, int(ax):int(bx)].astype(float).mean(axis=1)
    # 1-px columns at several screen px each: black and white, not the grey of a downscaled texture
    assert row.max() - row.min() > 150 and row.std() > 50, row
    page.keyboard.press("v")
    s.worker.idle()


def test_a_texture_far_larger_than_the_canvas_keeps_its_mipmaps(env):
    page, s = env["page"], env["s"]
    jump(env, "next_wide.png")
    state = photo_state(page, s)
    assert state["canvas"] and state["width"] > MIPMAPS_ABOVE * state["canvas"][0], state
    assert state["mipmaps"] is True and state["transparent"] is False, state  # minified past 2:1: no aliasing
    # viser's own settings come back on request (bench.app times both paths)
    page.evaluate("() => window.__dfpe.setPhotoTextures('viser')")
    jump(env, "next_2.png")
    state = photo_state(page, s, not_uuid=state["uuid"])
    assert state["mipmaps"] is True and state["transparent"] is True and state["bitmap"] is False, state
    assert block_colours_on_screen(page, s, env["photos"]["next_2.png"]).max() < 14
    page.evaluate("() => window.__dfpe.setPhotoTextures('auto')")


def test_holding_an_app_hotkey_leaves_the_camera_alone(env):
    """viser moves its camera while W/A/S/D/Q/E or an arrow is held; the app's hotkeys among
    them (S: stem tool, E: select tool here) must not nudge, dolly or orbit the photo."""
    page, s = env["page"], env["s"]
    jump(env, "next_1.png")
    photo_state(page, s)
    time.sleep(0.5)
    before = s.camera()
    stopped = page.evaluate("() => window.__dfpe.cameraKeysStopped || 0")
    page.mouse.move(5, 5)
    for key in ("s", "e"):
        page.keyboard.down(key)
        time.sleep(0.7)  # viser: 2 scene units a second forward (S); E elevates
        page.keyboard.up(key)
    time.sleep(0.5)
    after = s.camera()
    assert np.allclose(before.position, after.position, atol=1e-3), (before.position, after.position)
    assert np.allclose(before.wxyz, after.wxyz, atol=1e-6)
    assert s.tool == "edit"  # the hotkeys themselves still ran (S, then E)
    assert page.evaluate("() => window.__dfpe.cameraKeysStopped") > stopped
