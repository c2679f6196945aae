"""The canvas a labeller works in, in a real chromium: zoom to the cursor, framing, the view
that comes back on ``V``, resuming after a reload, Jump, and hotkeys after a dropdown.

Assertions read the server's view of the browser's camera (``session.camera()``) and the
pixels of screenshots (artifacts/app/canvas_*.png).
"""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from app.view import image_to_screen, screen_scale, screen_to_image

from .app_harness import ARTIFACTS, harness, settled, settles_where, wait_for
from .test_app_browser import canvas_box, clear_notifications, field, open_as, to_page

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("canvas"), {"zoomer": "admin"}) as e:
        yield e


def shot(page, name: str) -> np.ndarray:
    """Save a screenshot and return it as an RGB array (page CSS pixels at this viewport)."""
    from PIL import Image

    png = page.screenshot(path=str(ARTIFACTS / f"canvas_{name}.png"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def reset_and_settle(session, then=None):
    """``reset_view`` on the session's worker (and ``then()`` after it there), and the camera
    once it rests at the fitted view the server set."""
    target = {}

    def work():
        session.reset_view()
        target["position"] = session.camera().position.copy()
        if then is not None:
            then()

    session.run(work)
    session.worker.idle()
    return settles_where(session, lambda cam: np.allclose(cam.position, target["position"], rtol=2e-3, atol=0.5),
                         f"the camera at the fitted view {target['position']}")


def under_in(page, cam, xy: tuple[float, float]) -> tuple[float, float]:
    """The image pixel under page pixel ``xy`` for camera ``cam``."""
    box = canvas_box(page)
    return screen_to_image(((xy[0] - box["x"]) / box["width"], (xy[1] - box["y"]) / box["height"]), cam)


def _near(a: tuple[float, float], b: tuple[float, float], tol: float) -> bool:
    return abs(a[0] - b[0]) <= tol and abs(a[1] - b[1]) <= tol


def tab(env):
    """The module's one tab (opened by the first test that needs it)."""
    if "page" not in env:
        env["page"], env["s"] = open_as(env, "zoomer")
        try:  # the browser-side helpers arrive just after the first image
            env["page"].wait_for_function("() => !!(window.__dfpe && window.__dfpe.zoomToCursor)", timeout=5000)
        except Exception:  # noqa: BLE001 - the behaviour is what the tests check
            pass
    return env["page"], env["s"]


def test_wheel_zooms_toward_the_cursor(env):
    page, s = tab(env)
    reset_and_settle(s)
    w, h = s.image.width, s.image.height
    target = (0.18 * w, 0.22 * h)  # far from the view centre
    xy = to_page(page, s, *target)
    page.mouse.move(*xy)
    scale0 = screen_scale(s.camera())
    times = []
    for step in (-100, -100, -100, -100, -100, 100):
        before = s.camera().position.copy()
        t0 = time.perf_counter()
        page.mouse.wheel(0, step)
        wait_for(lambda: np.abs(s.camera().position - before).max() > 1e-6, what="the camera to move")
        times.append(time.perf_counter() - t0)
        # the image point under the pointer stays under it (1 image px here is < 1 screen px)
        cam = settles_where(s, lambda c: _near(under_in(page, c, xy), target, 2.0),
                            f"wheel step {step}: the camera at rest with {target} under the pointer")
    scale1 = screen_scale(cam)
    assert scale1 > 1.3 * scale0, (scale0, scale1)  # it did zoom in
    shot(page, "zoomed_at_cursor")
    print(f"wheel step → server camera update: median {1000 * float(np.median(times)):.0f} ms, "
          f"max {1000 * max(times):.0f} ms over {len(times)} steps")


def test_v_frames_like_the_initial_view(env):
    page, s = tab(env)
    first = reset_and_settle(s)
    img0 = shot(page, "fit_first")
    # zoom and pan about, then V
    page.mouse.move(300, 300)
    for _ in range(4):
        page.mouse.wheel(0, -150)
        time.sleep(0.1)
    page.mouse.move(200, 200)
    settled(s)
    clear_notifications(page)
    page.mouse.move(5, 5)
    page.keyboard.press("v")
    settles_where(s, lambda cam: np.allclose(cam.position, first.position, rtol=2e-3, atol=0.5),
                  f"the camera back at the first view {first.position}")
    img1 = shot(page, "fit_after_v")
    box = canvas_box(page)
    x0, x1 = int(box["x"] + 20), int(box["x"] + box["width"] - 460)  # left of the control panel
    diff = np.abs(img0[100:-100, x0:x1].astype(int) - img1[100:-100, x0:x1].astype(int)).mean()
    assert diff < 4.0, diff  # the same picture, not a closer one


def test_g_frames_the_selected_fruit(env):
    page, s = tab(env)
    from dfpe.schema import Box, Fruit, Orientation

    w, h = s.image.width, s.image.height
    box = Box(x1=0.05 * w, y1=0.65 * h, x2=0.20 * w, y2=0.80 * h)
    s.run(lambda: s.commit([*s.fruits, Fruit(box=box, orientation=Orientation.front)], select=len(s.fruits)))
    s.worker.idle()
    try:
        _frames_the_fruit(page, s, box)
    finally:  # the added fruit has no keypoints: left there, it would hold the next test's Jump
        s.run(lambda: s.commit(s.fruits[:-1]))
        s.worker.idle()


def _frames_the_fruit(page, s, box) -> None:
    assert s.selected == len(s.fruits) - 1
    clear_notifications(page)
    page.mouse.move(5, 5)
    page.keyboard.press("c")
    cbox = canvas_box(page)
    free_w = cbox["width"] - 430  # the canvas left of the control panel

    def centred(cam) -> bool:
        cx, cy = image_to_screen((box.x1 + box.x2) / 2, (box.y1 + box.y2) / 2, cam)
        return abs(cx * cbox["width"] - free_w / 2) <= 4 and abs(cy * cbox["height"] - cbox["height"] / 2) <= 4

    cam = settles_where(s, centred, "the camera at rest with the selected fruit centred left of the panel")
    left, _ = image_to_screen(box.x1, box.y1, cam)
    right, _ = image_to_screen(box.x2, box.y2, cam)
    fill = (right - left) * cbox["width"] / free_w
    _, top = image_to_screen(box.x1, box.y1, cam)
    _, bottom = image_to_screen(box.x2, box.y2, cam)
    fill = max(fill, (bottom - top))
    assert 0.5 <= fill <= 0.7, fill
    s.worker.idle()
    img = shot(page, "framed_fruit")
    # the selected box's yellow outline is drawn where the camera says its left edge is
    ex = int(cbox["x"] + left * cbox["width"])
    ey = int(cbox["y"] + cbox["height"] / 2)
    patch = img[ey - 20: ey + 20, ex - 3: ex + 4].reshape(-1, 3).astype(int)
    yellow = (patch[:, 0] > 200) & (patch[:, 1] > 190) & (patch[:, 2] < 140)
    assert yellow.sum() >= 10, patch[:10]


def test_jump_by_part_of_a_name_with_enter_and_reload_returns_there(env):
    page, s = tab(env)
    want = next(r for r in env["app"].app.project.page("all", None, 0, 100) if "000025" in r.name)
    index = env["app"].app.project.index_of(want.id, "all", None)
    assert index + 1 != 25  # "000025" as a position would be another image (or none)
    clear_notifications(page)
    jump = field(page, "Jump to")
    jump.fill("000025")
    jump.press("Enter")
    wait_for(lambda: s.image.id == want.id, what="Enter in Jump to reaching image 000025")
    s.worker.idle()
    # the browser has noted the image (a message on its way while the server moved on)
    page.wait_for_function("""(path) => Object.keys(localStorage).some(
        (k) => k.includes("dfpe.image.") && localStorage.getItem(k) === path)""", arg=want.path, timeout=10000)
    page.reload()
    app = env["app"]
    s2 = wait_for(lambda: next(x for x in app.sessions() if x is not s and x.annotator == "zoomer"
                               and x.image is not None), what="the reloaded session")
    # the tab's answer arrives after the first image is up (a silent tab must not hold it back)
    wait_for(lambda: s2.image.id == want.id, what=f"the reloaded tab back on {want.name}")
    s2.worker.idle()
    assert s2.image.id == want.id, (s2.image.name, want.name)
    nav = next(p for p in s2.panels if type(p).__name__ == "NavigationPanel")
    wait_for(lambda: want.name in page.locator("body").inner_text(), what="the image name on the page")
    assert want.name in nav.where.content
    env["s"] = s2


def test_hotkeys_work_after_the_filter_dropdown(env):
    page, s = tab(env)
    nav = next(p for p in s.panels if type(p).__name__ == "NavigationPanel")
    page.locator(f"[id='{nav.filter._impl.uuid}']").click()
    page.get_by_role("option", name="done", exact=True).click()
    wait_for(lambda: s.filter == "done", what="filter 'done' chosen")
    page.locator(f"[id='{nav.filter._impl.uuid}']").click()
    page.get_by_role("option", name="all", exact=True).click()
    wait_for(lambda: s.filter == "all", what="filter 'all' chosen again")
    s.worker.idle()
    first = s.image.id
    time.sleep(0.2)
    page.keyboard.press("d")  # no click on the canvas first: the dropdown must have let go
    wait_for(lambda: s.image.id != first, timeout=5, what="D stepping to the next image after the dropdown")
    assert nav.filter.value == "all"


def scene_to_page(page, cam, p: np.ndarray) -> np.ndarray:
    """Page pixels of scene points (n, 3) through the server's view of the camera."""
    import math

    box = canvas_box(page)
    pc = (np.asarray(p, float) - cam.position) @ cam.rotation()
    t = math.tan(cam.fov / 2.0)
    aspect = cam.width / max(cam.height, 1)
    sx = pc[:, 0] / pc[:, 2] / (2.0 * t * aspect) + 0.5
    sy = pc[:, 1] / pc[:, 2] / (2.0 * t) + 0.5
    return np.stack([box["x"] + sx * box["width"], box["y"] + sy * box["height"]], axis=1)


def test_pose_overlay_keeps_markers_clear_and_the_spheroid_on_the_photo(env):
    page, s = tab(env)
    from dfpe.schema import Box, Fruit, Keypoint, Orientation

    from app.overlay import NAVEL

    w, h = s.image.width, s.image.height
    # a tilted front fruit under the view's centre (where the old arrow, seen head-on, lay
    # right over the navel marker)
    s.run(lambda: s.reset_view())
    cam0 = settled(s)
    cu = float(cam0.position[0]) / w
    f = Fruit(box=Box(x1=(cu - 0.095) * w, y1=0.37 * h, x2=(cu + 0.095) * w, y2=0.62 * h), orientation=Orientation.front,
              stem=Keypoint(x=(cu - 0.025) * w, y=0.39 * h), navel=Keypoint(x=(cu + 0.02) * w, y=0.59 * h))
    keep = list(s.fruits)
    reset_and_settle(s, lambda: s.commit([*keep, f], select=len(keep)))
    i = len(keep)
    s.run(lambda: s.refresh_fruits())  # markers sized for the settled camera
    s.worker.idle()
    time.sleep(0.5)
    clear_notifications(page)
    page.mouse.move(5, 5)
    img = shot(page, "pose_visible")
    # the arrow stops short of the navel: the marker's centre shows the navel's own blue
    nx, ny = (int(round(c)) for c in to_page(page, s, f.navel.x, f.navel.y))
    centre = img[ny - 1: ny + 2, nx - 1: nx + 2].reshape(-1, 3)
    assert like(centre, NAVEL).all(), centre
    # the spheroid sits on the photo: centred in the image plane, and its front half (the half
    # the photo does not hide) projects inside the fruit's box
    sph = s.client.scene.get_handle_by_name(f"/fruits/{i}/pose/spheroid")
    assert sph is not None and abs(float(sph.position[2])) < 1e-6, sph.position
    from viser import transforms as tf

    rng = np.random.default_rng(0)
    unit = rng.normal(size=(4000, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    pts = (unit * np.asarray(sph.scale)) @ tf.SO3(np.asarray(sph.wxyz)).as_matrix().T + np.asarray(sph.position)
    front = pts[pts[:, 2] <= 0]
    xy = scene_to_page(page, s.camera(), front)
    (bx1, by1), (bx2, by2) = to_page(page, s, f.box.x1, f.box.y1), to_page(page, s, f.box.x2, f.box.y2)
    assert xy[:, 0].min() >= bx1 - 2 and xy[:, 0].max() <= bx2 + 2, (xy[:, 0].min(), xy[:, 0].max(), bx1, bx2)
    assert xy[:, 1].min() >= by1 - 2 and xy[:, 1].max() <= by2 + 2, (xy[:, 1].min(), xy[:, 1].max(), by1, by2)
    env["pose_fruit"] = i


def like(px: np.ndarray, colour) -> np.ndarray:
    """Pixels (n, 3) of ``colour``'s hue: the same dominant channel, clearly saturated (the
    markers are lit spheres, so their shade varies; the photo's sky and leaves do not pass)."""
    px = px.astype(int)
    return (px.argmax(axis=1) == int(np.argmax(colour))) & (px.max(axis=1) - px.min(axis=1) > 80)


def ring_profile(img: np.ndarray, xy: tuple[float, float], radius: float, colour) -> tuple[float, bool]:
    """Share of points on a circle round ``xy`` drawn in ``colour``, and whether the centre is."""
    t = np.linspace(0, 2 * np.pi, 72, endpoint=False)[:, None]
    rr = radius * np.linspace(0.7, 1.3, 9)[None, :]  # an annulus: a blurred line still counts
    xs = np.round(xy[0] + rr * np.cos(t)).astype(int)
    ys = np.round(xy[1] + rr * np.sin(t)).astype(int)
    near = like(img[ys.ravel(), xs.ravel()], colour).reshape(xs.shape).any(axis=1)
    cx, cy = int(round(xy[0])), int(round(xy[1]))
    c = like(img[cy - 1: cy + 2, cx - 1: cx + 2].reshape(-1, 3), colour)
    return float(near.mean()), bool(c.all())


def test_occluded_keypoints_are_hollow_dashed_rings(env):
    page, s = tab(env)
    from app.overlay import NAVEL, STEM

    i = env.get("pose_fruit", len(s.fruits) - 1)
    s.run(lambda: s.select(i))
    s.worker.idle()
    f = s.fruits[i]
    scale = screen_scale(s.camera())
    from app.markers import RING_SCALE

    r_px = 7.0 * RING_SCALE  # the selected marker's radius × the ring's, in screen px
    clear_notifications(page)
    page.mouse.move(5, 5)
    vis = shot(page, "keypoints_visible")
    stem_xy = to_page(page, s, f.stem.x, f.stem.y)
    _, stem_filled = ring_profile(vis, stem_xy, r_px, STEM)
    assert stem_filled  # a visible stem: a filled red disc
    page.keyboard.press("1")
    wait_for(lambda: not s.fruits[i].stem.visible, what="stem occluded (1)")
    s.worker.idle()
    time.sleep(0.5)
    occ = shot(page, "keypoint_stem_occluded")
    share, filled = ring_profile(occ, stem_xy, r_px, STEM)
    assert not filled, "an occluded stem must not look like a visible one (filled)"
    assert 0.2 <= share <= 0.9, share  # a dashed ring: about half the circle drawn
    _, navel_filled = ring_profile(occ, to_page(page, s, f.navel.x, f.navel.y), r_px, NAVEL)
    assert navel_filled  # the visible navel next to it is still a filled disc
    page.keyboard.press("1")
    wait_for(lambda: s.fruits[i].stem.visible, what="stem visible again")
    assert scale > 0


def test_brightness_contrast_gamma_change_the_view_only(env):
    page, s = tab(env)
    import hashlib

    from dfpe.imageio import read_image

    s.run(lambda: s.reset_view())
    settled(s)
    row = s.image
    disk = hashlib.sha256(row.abs_path.read_bytes()).hexdigest()
    clear_notifications(page)
    page.mouse.move(5, 5)
    before = shot(page, "display_before")
    title = page.get_by_text("Display", exact=True).first
    thumb = page.locator("xpath=//label[normalize-space(.)='Gamma']/ancestor::*[.//*[@role='slider']][1]"
                         "//*[@role='slider']").first
    if not thumb.is_visible():
        title.click()  # the folder starts collapsed
    thumb.focus()
    for _ in range(8):
        page.keyboard.press("ArrowRight")  # gamma 1.0 → 1.8
    wait_for(lambda: s.view_adjust.gamma >= 1.7, what="gamma raised through the slider")
    s.worker.idle()
    assert s.image.id == row.id  # the arrow keys moved the slider, not to another image
    time.sleep(0.8)
    page.mouse.move(5, 5)
    after = shot(page, "display_gamma")
    box = canvas_box(page)
    (x1, y1), (x2, y2) = to_page(page, s, 0, 0), to_page(page, s, row.width, row.height)
    x1, y1 = max(int(x1) + 5, int(box["x"])), max(int(y1) + 5, 0)
    x2, y2 = min(int(x2) - 5, int(box["x"] + box["width"] - 450)), min(int(y2) - 5, after.shape[0])
    lum0 = before[y1:y2, x1:x2].mean()
    lum1 = after[y1:y2, x1:x2].mean()
    assert lum1 > lum0 + 15, (lum0, lum1)  # the shadows lifted on screen
    # ... and nowhere else: the file, the decoded cache and the stored row are as they were
    assert hashlib.sha256(row.abs_path.read_bytes()).hexdigest() == disk
    assert np.array_equal(env["app"].app.images.get(row.abs_path), read_image(row.abs_path)) or row.width > 4096
    assert env["app"].app.project.image(row.id).sha256 == row.sha256
    page.get_by_role("button", name="Reset display").click()
    wait_for(lambda: s.view_adjust.identity, what="the display reset")


def test_a_photo_over_the_texture_limit_says_so_and_shows_real_pixels_zoomed_in(env):
    page, s = tab(env)
    import cv2

    project = env["app"].app.project
    folder = env["project"] / "images" / "big"
    folder.mkdir(parents=True, exist_ok=True)
    big = np.full((4000, 6000, 3), 128, np.uint8)
    big[1900:2100, 2900:3100, :] = 0
    big[1900:2100, 2900:3100:2, :] = 255  # 1-px stripes: the downscaled texture turns them grey
    cv2.circle(big, (1000, 1000), 400, (200, 60, 160), -1)
    assert cv2.imwrite(str(folder / "big_stripes.png"), big)
    project.add_images([folder], progress=False)
    clear_notifications(page)
    jump = field(page, "Jump to")
    jump.fill("big_stripes")
    jump.press("Enter")
    wait_for(lambda: s.image is not None and s.image.name == "big_stripes.png", what="the 6000×4000 photo")
    s.worker.idle()
    wait_for(lambda: "shown downscaled to 4096×2731 (×0.68)" in page.locator("body").inner_text(),
             what="the page saying the photo is downscaled")
    display = next(p for p in s.panels if type(p).__name__ == "DisplayPanel")
    assert display.detail.rect is None  # fitted: the texture is enough
    s.run(lambda: s.frame_box((2950.0, 1950.0, 3050.0, 2050.0)))
    wait_for(lambda: display.detail.rect is not None, what="the full-resolution crop")
    s.worker.idle()
    x0, y0, x1, y1 = display.detail.rect
    assert x0 <= 2950 and y0 <= 1950 and x1 >= 3050 and y1 >= 2050
    assert np.array_equal(display.detail.handle.image, big[y0:y1, x0:x1, ::-1])  # real pixels (cv2 wrote BGR)
    time.sleep(1.0)
    page.mouse.move(5, 5)
    img = shot(page, "big_zoomed")
    cx, cy = (int(round(c)) for c in to_page(page, s, 3000.0, 2000.0))
    row = img[cy, cx - 40: cx + 40].astype(float).mean(axis=1)
    assert row.max() - row.min() > 120 and row.std() > 40, row  # the stripes, not a grey smear
    page.keyboard.press("v")
    wait_for(lambda: display.detail.rect is None, what="the crop dropped when zoomed out")
    assert s.client.scene.get_handle_by_name("/image_detail") is None
