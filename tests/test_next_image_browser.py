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


def _photo(seed: int, w: int = W, h: int = H) -> np.ndarray:
    rng = np.random.default_rng(seed)
    colours = rng.integers(20, 236, (GRID[1], GRID[0], 3)).astype(np.uint8)
    img = np.repeat(np.repeat(colours, h // GRID[1], axis=0), w // GRID[0], axis=1)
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
        tall = _photo(1700, H, W)  # a portrait photo after the landscape ones (sorted by name)
        assert cv2.imwrite(str(folder / "next_tall.png"), tall[:, :, ::-1])
        e["photos"]["next_tall.png"] = tall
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
    # the box hands the keyboard back to the hotkeys 130 ms after Enter (app.client_js): a key
    # pressed before that is typed into it (a jump to the image already shown returns at once)
    wait_for(lambda: page.evaluate("() => document.activeElement.tagName !== 'INPUT'"), what="the hotkeys back")
    s.worker.idle()


def photo_state(page, s, not_uuid: str | None = None) -> dict:
    """The photo node's texture once the page has drawn one of the shown image's size (and,
    with ``not_uuid``, one other than that texture)."""
    w, h = s.image.width, s.image.height

    def ready() -> dict | None:
        p = page.evaluate("() => window.__dfpe.photos['/image'] || null")
        return p if p and (p["width"], p["height"]) == (w, h) and p["uuid"] != not_uuid else None

    return wait_for(ready, what="the photo's texture")


def quiet(page) -> None:
    """Until the page has decoded and put on screen every photo the server sent (its stages too)."""
    last = [None]

    def still() -> bool:
        now = page.evaluate("() => { const e = window.__dfpe.early; return [e.seq, e.busy, e.jobs.length,"
                            " window.__dfpe.hold.msgs.length]; }")
        done = now == last[0] and not now[1] and now[2] == 0 and now[3] == 0
        last[0] = now
        return done

    time.sleep(0.3)
    wait_for(lambda: still() or time.sleep(0.3), what="the page done with the photos sent")


def next_in_two_stages(env, name: str, seq: int) -> tuple[dict, list[dict]]:
    """D to the photo ``name``: its texture's state once drawn, and the stages the page
    decoded since photo number ``seq`` once there are two (the preview, then the full photo)."""
    page, s = env["page"], env["s"]
    page.mouse.move(5, 5)
    page.keyboard.press("d")
    wait_for(lambda: s.image is not None and s.image.name == name, what=name)
    s.worker.idle()
    state = photo_state(page, s)
    stages = wait_for(lambda: (lambda h: h if len(h) >= 2 else None)(page.evaluate(
        "(seq) => window.__dfpe.early.history.filter((h) => h.seq > seq)", seq)), what="both stages")
    return state, stages


def current_uuid(page) -> str | None:
    return page.evaluate("() => (window.__dfpe.photos['/image'] || {}).uuid || null")


def block_colours_on_screen(page, s, img: np.ndarray) -> np.ndarray:
    """|screen − photo| at each colour block's centre (9×9 px means), once the canvas is still."""
    time.sleep(0.6)
    page.mouse.move(5, 5)
    screen = shot(page, s.image.name.removesuffix(".png"))
    box = canvas_box(page)
    errs = []
    bw, bh = img.shape[1] // GRID[0], img.shape[0] // GRID[1]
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


def _assert_real_pixels_zoomed_in(page, s, name: str) -> None:
    """Zoomed onto the stripes, 1-px columns at several screen px each show black and white,
    not the grey of a downscaled texture; then back to the fitted view."""
    (y0, y1), (x0, x1) = (STRIPES[0].start, STRIPES[0].stop), (STRIPES[1].start, STRIPES[1].stop)
    s.run(lambda: s.frame_box((float(x0), float(y0), float(x1), float(y1))))
    s.worker.idle()
    time.sleep(1.0)
    page.mouse.move(5, 5)
    img = shot(page, name)
    cy = int(round(to_page(page, s, (x0 + x1) / 2, (y0 + y1) / 2)[1]))
    (ax, _), (bx, _) = to_page(page, s, x0 + 20, 0), to_page(page, s, x1 - 20, 0)
    row = img[cy, int(ax):int(bx)].astype(float).mean(axis=1)
    assert row.max() - row.min() > 150 and row.std() > 50, row
    page.keyboard.press("v")
    s.worker.idle()


def test_zoomed_in_the_photo_shows_its_real_pixels(env):
    page, s = env["page"], env["s"]
    jump(env, "next_1.png")
    photo_state(page, s)
    _assert_real_pixels_zoomed_in(page, s, "zoomed_stripes")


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


def test_a_next_photo_shows_its_preview_first_then_the_full_texture(env):
    """Two stages (app.overlay TWO_STAGE, app/client_js.py): the server sends a 960×540 copy,
    then the full photo; the page decodes them in that order, puts each on the photo, and holds
    viser's queue only while a photo is being decoded. The canvas settles on the full texture."""
    from app.images import PREVIEW_SIDE

    page, s = env["page"], env["s"]
    jump(env, "next_0.png")
    photo_state(page, s)
    quiet(page)
    before = page.evaluate("() => ({seq: window.__dfpe.early.seq, timeouts: window.__dfpe.hold.timeouts,"
                           " held: window.__dfpe.hold.held})")
    state, stages = next_in_two_stages(env, "next_1.png", before["seq"])
    preview, full = stages[0], stages[-1]
    assert preview["preview"] and max(preview["size"]) == PREVIEW_SIDE and preview["size"] == [PREVIEW_SIDE, PREVIEW_SIDE * H // W]
    assert full["size"] == [W, H] and not full["preview"]
    assert preview["swapped"] and full["swapped"] and preview["decoded"] <= full["decoded"], stages
    hold = page.evaluate("() => ({timeouts: window.__dfpe.hold.timeouts, held: window.__dfpe.hold.held,"
                         " left: window.__dfpe.hold.msgs.length, last: window.__dfpe.hold.lastTimeout || null})")
    assert hold["held"] > before["held"] and hold["timeouts"] == before["timeouts"] and hold["left"] == 0, (hold, stages)
    # settled: the full-resolution texture, with this photo's colours, viser's own texture
    # holding it (its bytes came last) without a second decode
    assert (state["width"], state["height"]) == (W, H) and state["bitmap"], state
    wait_for(lambda: not page.evaluate("() => window.__dfpe.photos['/image'].own"), what="viser's texture back")
    assert block_colours_on_screen(page, s, env["photos"]["next_1.png"]).max() < 14
    assert block_colours_on_screen(page, s, env["photos"]["next_0.png"]).max() > 30


def test_zoomed_in_after_a_two_stage_switch_the_photo_shows_its_real_pixels(env):
    """The stripes (1-px columns) are only in the full texture: zoomed in right after a next
    image, they are black and white, not the preview's grey."""
    page, s = env["page"], env["s"]
    jump(env, "next_0.png")
    photo_state(page, s)
    page.mouse.move(5, 5)
    page.keyboard.press("d")
    wait_for(lambda: s.image is not None and s.image.name == "next_1.png", what="the next image")
    s.worker.idle()
    _assert_real_pixels_zoomed_in(page, s, "zoomed_stripes_after_next")


def test_viser_s_empty_background_pass_is_left_out_without_changing_a_pixel(env):
    """viser's background-image plane covers the view and discards every fragment while no
    background image is set: the app's path leaves it out of the frame (one draw call fewer
    of two here), and the canvas is pixel for pixel what it was with it."""
    page, s = env["page"], env["s"]
    jump(env, "next_2.png")
    photo_state(page, s)
    clear_notifications(page)
    page.mouse.move(5, 5)
    box = canvas_box(page)
    area = (slice(int(box["y"]) + 2, int(box["y"] + box["height"]) - 2),
            slice(int(box["x"]) + 2, int(box["x"] + box["width"]) - 450))

    def frame(mode: str) -> tuple[np.ndarray, dict]:
        page.evaluate("(m) => window.__dfpe.setPhotoTextures(m)", mode)
        time.sleep(1.0)
        info = page.evaluate("() => ({calls: window.__viserTestpoints.rendererInfo.render.calls,"
                             " skipped: !!window.__dfpe.backgroundSkipped})")
        return shot(page, f"background_{mode}")[area].astype(int), info

    with_pass, drawn = frame("early")  # the path before: viser's plane drawn
    without, left_out = frame("auto")
    assert drawn["skipped"] is False and left_out["skipped"] is True
    assert left_out["calls"] == drawn["calls"] - 1, (drawn, left_out)
    assert np.abs(with_pass - without).max() == 0
    assert block_colours_on_screen(page, s, env["photos"]["next_2.png"]).max() < 14


def test_a_next_image_updates_the_fruit_nodes_in_place_and_removes_the_rest(env):
    """app.overlay IN_PLACE: the next image's fruits are drawn over the nodes of the same
    names (the same viser handles, moved), the nodes of a fruit the new image lacks are
    removed, in the browser too, and the new boxes are where the new fruits are."""
    from dfpe.schema import Box, Fruit, Keypoint, Orientation

    page, s = env["page"], env["s"]
    jump(env, "next_0.png")
    first = s.image

    def fruits(n: int, dx: float) -> list[Fruit]:
        return [Fruit(box=Box(x1=100 + 400 * k + dx, y1=200, x2=300 + 400 * k + dx, y2=500), orientation=Orientation.front,
                      stem=Keypoint(x=200 + 400 * k + dx, y=230), navel=Keypoint(x=205 + 400 * k + dx, y=470))
                for k in range(n)]

    s.run(lambda: s.commit(fruits(3, 0.0)))
    s.worker.idle()
    page.mouse.move(5, 5)
    page.keyboard.press("d")
    wait_for(lambda: s.image is not None and s.image.name == "next_1.png", what="the next image")
    s.worker.idle()
    s.run(lambda: s.commit(fruits(2, 60.0)))
    s.worker.idle()
    before = dict(s.overlay._live)
    assert {f"/fruits/{i}/{p}" for i in range(2) for p in ("box", "stem", "navel")} <= set(before)
    page.keyboard.press("a")  # back to next_0's three fruits, then on to next_1's two
    wait_for(lambda: s.image is not None and s.image.id == first.id, what="the image before")
    s.worker.idle()
    assert "/fruits/2/box" in s.overlay._live
    page.keyboard.press("d")
    wait_for(lambda: s.image is not None and s.image.name == "next_1.png", what="the next image again")
    s.worker.idle()
    live = s.overlay._live
    for name in (f"/fruits/{i}/{p}" for i in range(2) for p in ("box", "stem", "navel")):
        assert live[name] is before[name], name  # the same node, updated in place
    assert not any(n.startswith("/fruits/2") for n in live)
    assert live["/fruits/1/stem"].position[0] == 200 + 400 + 60.0
    tree = wait_for(lambda: (lambda t: t if "/fruits/1/box" in t and not any(k.startswith("/fruits/2") for k in t) else None)(
        page.evaluate("() => Object.keys(window.__viserSceneTree.getState())")), what="the browser's scene tree")
    assert "/fruits/0/stem" in tree
    # on screen: the second box's left edge where the new image has it, not where the old one
    # had it, and no third box (beside each, the photo's own colour)
    time.sleep(0.6)
    page.mouse.move(5, 5)
    img = shot(page, "in_place_fruits")
    photo = env["photos"]["next_1.png"]

    def off_photo(u: float, v: float) -> int:
        x, y = (int(round(t)) for t in to_page(page, s, u, v))
        patch = img[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
        return int(np.abs(patch - photo[int(v), int(u)].astype(int)).sum(axis=1).max())

    assert off_photo(100 + 400 + 60.0, 350) > 60  # the line
    assert off_photo(100 + 400 + 0.0, 350) < 40  # where next_0's second box was
    assert off_photo(100 + 800 + 0.0, 350) < 40  # where next_0's third box was
    s.run(lambda: s.commit([]))  # the other tests' photos without fruits again
    s.worker.idle()
    jump(env, "next_0.png")
    s.run(lambda: s.commit([]))
    s.worker.idle()


def test_a_next_image_updates_the_proposal_nodes_in_place_and_removes_the_rest(env):
    """Pre-annotation's proposals go the fruits' way (app.overlay IN_PLACE): the next image's
    proposals are drawn over the nodes of the same names, those the new image lacks (or the
    threshold now hides) are removed, in the browser too, and those it shows again come back."""
    from dfpe.schema import Box, Fruit, Keypoint, Orientation

    page, s = env["page"], env["s"]

    def proposals(n: int, dx: float, conf: float, stem: bool = True) -> list[Fruit]:
        return [Fruit(box=Box(x1=100 + 400 * k + dx, y1=200, x2=300 + 400 * k + dx, y2=500), orientation=Orientation.back,
                      stem=Keypoint(x=200 + 400 * k + dx, y=230) if stem else None,
                      navel=Keypoint(x=205 + 400 * k + dx, y=470), confidence=conf + 0.01 * k)
                for k in range(n)]

    def tree() -> list[str]:
        return page.evaluate("() => Object.keys(window.__viserSceneTree.getState())")

    jump(env, "next_0.png")
    first = s.image
    s.run(lambda: s.set_proposals(proposals(3, 0.0, 0.8)))
    s.worker.idle()
    page.mouse.move(5, 5)
    page.keyboard.press("d")
    wait_for(lambda: s.image is not None and s.image.name == "next_1.png", what="the next image")
    s.worker.idle()
    s.run(lambda: s.set_proposals(proposals(2, 60.0, 0.5, stem=False)))
    s.worker.idle()
    before = dict(s.overlay._live)
    assert {f"/proposals/{j}/{p}" for j in range(2) for p in ("box", "label", "navel")} <= set(before)
    page.keyboard.press("a")
    wait_for(lambda: s.image is not None and s.image.id == first.id, what="the image before")
    s.worker.idle()
    live = s.overlay._live
    assert "/proposals/2/box" in live and "/proposals/0/stem" in live
    assert live["/proposals/0/box"] is before["/proposals/0/box"]  # one node, moved
    assert live["/proposals/1/label"].text == "proposal 2 0.81 back"
    page.keyboard.press("d")
    wait_for(lambda: s.image is not None and s.image.name == "next_1.png", what="the next image again")
    s.worker.idle()
    live = s.overlay._live
    for name in (f"/proposals/{j}/{p}" for j in range(2) for p in ("box", "label", "navel")):
        assert live[name] is before[name], name
    assert not any(n.startswith("/proposals/2") or n.endswith("/stem") for n in live if n.startswith("/proposals"))
    assert live["/proposals/1/navel"].position[0] == 205 + 400 + 60.0
    wait_for(lambda: (lambda t: "/proposals/1/box" in t and not any(k.startswith("/proposals/2") for k in t)
                      and "/proposals/0/stem" not in t)(tree()), what="the browser's scene tree without the rest")
    # the threshold between the two: proposal 1 (0.51) stays, proposal 0 (0.50) goes, and comes back
    s.run(lambda: (setattr(s, "threshold", 0.505), s.refresh_fruits()))
    s.worker.idle()
    assert not any(n.startswith("/proposals/0/") for n in s.overlay._live)
    assert s.overlay._live["/proposals/1/box"] is before["/proposals/1/box"]
    wait_for(lambda: (lambda t: "/proposals/1/box" in t and "/proposals/0/box" not in t)(tree()), what="proposal 0 hidden")
    s.run(lambda: (setattr(s, "threshold", 0.3), s.refresh_fruits()))
    s.worker.idle()
    wait_for(lambda: "/proposals/0/box" in tree(), what="proposal 0 shown again")
    s.run(lambda: s.set_proposals([]))  # the other tests' photos without proposals again
    s.worker.idle()
    assert not any(n.startswith("/proposals") for n in s.overlay._live)
    wait_for(lambda: not any(k.startswith("/proposals/") for k in tree()), what="no proposal nodes")
    jump(env, "next_0.png")
    s.run(lambda: s.set_proposals([]))
    s.worker.idle()


def test_a_next_photo_of_another_size_keeps_the_node_and_comes_in_two_stages(env):
    """app.overlay RESIZE_IN_PLACE: a portrait photo after a landscape one is put on the
    mounted photo node (its plane resized after the bytes, so the page applies both at once),
    in two stages like a photo of the same size, instead of a new node on viser's own path;
    the view is fitted to it and shows its colours, and the way back does the same."""
    from app.images import PREVIEW_SIDE

    page, s = env["page"], env["s"]
    jump(env, "next_2.png")
    photo_state(page, s)
    quiet(page)
    node = s.overlay._image_handle
    before = page.evaluate("() => ({seq: window.__dfpe.early.seq, node: window.__dfpe.early.nodeSeq,"
                           " timeouts: window.__dfpe.hold.timeouts, resized: window.__dfpe.early.resized})")
    state, stages = next_in_two_stages(env, "next_tall.png", before["seq"])
    # the page put the plane of the new size on with the preview's texture (no frame of the
    # portrait stretched over the landscape's plane), and viser's own plane took over after
    assert page.evaluate("() => window.__dfpe.early.resized") == before["resized"] + 1
    wait_for(lambda: page.evaluate("() => window.__dfpe.early.plane === null"), what="viser's own plane")
    assert s.overlay._image_handle is node and (node.render_width, node.render_height) == (float(H), float(W))
    assert stages[0]["preview"] and stages[0]["size"] == [PREVIEW_SIDE * H // W, PREVIEW_SIDE], stages
    assert stages[-1]["size"] == [H, W] and stages[0]["swapped"] and stages[-1]["swapped"], stages
    after = page.evaluate("() => ({node: window.__dfpe.early.nodeSeq, timeouts: window.__dfpe.hold.timeouts})")
    assert after == {"node": before["node"], "timeouts": before["timeouts"]}  # no new node; never held to the limit
    assert (state["width"], state["height"]) == (H, W)
    quiet(page)
    assert block_colours_on_screen(page, s, env["photos"]["next_tall.png"]).max() < 14
    page.keyboard.press("a")
    wait_for(lambda: s.image is not None and s.image.name == "next_2.png", what="the landscape photo again")
    s.worker.idle()
    photo_state(page, s)
    quiet(page)
    assert s.overlay._image_handle is node and (node.render_width, node.render_height) == (float(W), float(H))
    assert block_colours_on_screen(page, s, env["photos"]["next_2.png"]).max() < 14


def test_a_reconnect_drops_what_was_held_for_the_connection_before(env):
    """A photo's bytes hold viser's queue (app/client_js.py); a reconnect in that window
    replays the server's scene into a cleared queue, and what was held for the connection
    before must not be applied over the replay (it would put the old photo on the new node).
    viser makes a new ``sendMessage`` on each connect: the page then drops what it held."""
    import cv2

    page, s = env["page"], env["s"]
    jump(env, "next_0.png")
    photo_state(page, s)
    quiet(page)
    ok, jpg = cv2.imencode(".jpg", env["photos"]["next_1.png"][:, :, ::-1])
    assert ok
    r = page.evaluate("""(bytes) => {
      const d = window.__dfpe, m = d.mutable(), q = m.messageQueue, dropped = d.hold.dropped, seq = d.early.seq + 1;
      q.push({type: "SceneNodeUpdateMessage", name: "/image", updates: {_data: new Uint8Array(bytes), _format: "jpeg"}});
      const held = d.hold.msgs.length, send = m.sendMessage;
      m.sendMessage = (msg) => send(msg);  // the next connection's, as viser's connect makes one
      q.push({type: "SetSceneNodeVisibilityMessage", name: "/image", visible: true});  // its replay
      m.sendMessage = send;
      return {held, left: d.hold.msgs.length, dropped: d.hold.dropped - dropped, seq};
    }""", list(jpg.tobytes()))
    assert (r["held"], r["left"], r["dropped"]) == (1, 0, 1), r
    quiet(page)
    shown = page.evaluate("(seq) => window.__dfpe.early.history.filter((h) => h.seq >= seq)", r["seq"])
    assert shown == [], shown  # decoded, never put on the photo
    assert block_colours_on_screen(page, s, env["photos"]["next_0.png"]).max() < 14
    # and the page goes on as before
    state, stages = next_in_two_stages(env, "next_1.png", r["seq"])
    assert stages[-1]["swapped"] and (state["width"], state["height"]) == (W, H)
    assert block_colours_on_screen(page, s, env["photos"]["next_1.png"]).max() < 14
