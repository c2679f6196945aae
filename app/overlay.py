"""Drawing one image's fruits, proposals and poses into one client's 3D scene.

Only drawing lives here: numbers come from ``dfpe.geometry`` (``PoseResult``,
``ellipse_polylines``), positions follow ``app.view``'s mapping (scene = photo camera frame,
1 unit = 1 px). Drag gestures on keypoints and box handles are handed to ``on_drag`` with a
target key; this module never edits fruits itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfpe.geometry import PoseResult, ellipse_polylines
from dfpe.schema import Fruit, Orientation

from .edits import confidence
from .images import PREVIEW_QUALITY, preview_of
from .labels import pose_line
from .markers import RING_SCALE, ring_segments
from .view import OVERLAY_Z, image_node_position

FRONT = (60, 220, 90)
BACK = (255, 150, 40)
SELECTED = (255, 235, 60)
PROPOSAL = (220, 80, 255)
STEM = (235, 40, 40)
NAVEL = (40, 120, 255)
HANDLE = (250, 250, 250)
WARN = (255, 60, 60)
#: An occluded keypoint's fill: almost clear, its dashed ring says what it is.
OCCLUDED_FILL_OPACITY = 0.12
#: Screen pixels kept clear between the 3D arrow's tip and the keypoint it points at.
ARROW_GAP_PX = 6.0
#: Swap the texture of the mounted image node when the size is unchanged (bench.app measured
#: no latency difference either way under SwiftShader; it is less work for the browser).
UPDATE_IN_PLACE = True
#: Redraw the fruits by updating the nodes of the same names in place (boxes, keypoints,
#: handles, labels, pose) and removing only those left over: in viser each removed and
#: re-added node is a React unmount and mount and a new three.js object in every browser.
IN_PLACE = True
#: A next photo of another size (a portrait phone photo after a landscape one) goes the same
#: way, the mounted node given the new plane, instead of a new node on viser's own path.
RESIZE_IN_PLACE = True
#: A next photo of the size already shown goes in two stages: app.images' preview at once,
#: the full texture after the rest of the switch (:meth:`Overlay.finish_image`).
TWO_STAGE = True

#: A drag target: ("kp", fruit, "stem"|"navel"), ("corner", fruit, 0..3) or ("centre", fruit, 0).
Target = tuple[str, int, Any]
DragCallback = Callable[[Target, Any], None]


@dataclass
class DrawOptions:
    selected: int | None = None
    pose_all: bool = False
    visible: bool = True
    #: Screen pixels per image pixel, so handles keep a constant size on screen.
    screen_scale: float = 1.0
    m: float = 1.4


def _rect_segments(x1: float, y1: float, x2: float, y2: float, z: float = OVERLAY_Z) -> np.ndarray:
    c = np.array([[x1, y1], [x2, y1], [x2, y2], [x1, y2]], dtype=np.float32)
    seg = np.stack([c, np.roll(c, -1, axis=0)], axis=1)
    return np.concatenate([seg, np.full((4, 2, 1), z, np.float32)], axis=2)


def _loop_segments(points: np.ndarray, z: float = OVERLAY_Z) -> np.ndarray:
    p = np.concatenate([points, np.full((len(points), 1), z)], axis=1).astype(np.float32)
    return np.stack([p, np.roll(p, -1, axis=0)], axis=1)


def _rotation_x_to(d: np.ndarray) -> np.ndarray:
    """wxyz of a rotation taking the x axis onto the unit vector d (for the spheroid)."""
    from viser import transforms as tf

    d = d / (np.linalg.norm(d) or 1.0)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(helper, d)
    y /= np.linalg.norm(y)
    z = np.cross(d, y)
    return tf.SO3.from_matrix(np.stack([d, y, z], axis=1)).wxyz


class Overlay:
    def __init__(self, client: Any, on_drag: DragCallback) -> None:
        self.client = client
        self.scene = client.scene
        self.on_drag = on_drag
        self._image_handle: Any = None
        self.two_stage = TWO_STAGE  # bench.app turns it off to time the path before
        self.resize_in_place = RESIZE_IN_PLACE  # likewise
        self._full: np.ndarray | None = None  # the full texture still to send after a preview
        #: Live handles by scene name, so a drag preview updates nodes in place: creating a viser
        #: handle costs milliseconds, assigning a prop a few microseconds.
        self._live: dict[str, Any] = {}
        self.in_place = IN_PLACE  # bench.app turns it off to time the path before
        self._touched: set[str] | None = None  # the live names drawn by the in-place pass under way
        self._fruit_count = 0  # fruits the last in-place pass drew
        self._proposals_drawn: set[int] = set()  # the proposals it drew (those above the threshold)

    # -- the image -------------------------------------------------------------------------
    def show_image(self, rgb: np.ndarray, width: int, height: int, jpeg_quality: int = 88,
                   preview: bool = False) -> None:
        """The photo spans ``width × height`` scene units whatever the texture's own size.
        ``preview``: a next photo; when it swaps in place, its small copy goes now and the full
        texture at :meth:`finish_image` (the browser shows the copy until it has the full one)."""
        w, h = width, height
        self._full = None
        old = self._image_handle
        resize = old is not None and (old.render_width, old.render_height) != (float(w), float(h))
        if UPDATE_IN_PLACE and old is not None and (self.resize_in_place or not resize):
            if not (preview and self.two_stage and self._preview_first(old, rgb)):
                old.image = rgb  # swap the texture, keep the mounted node (much cheaper to draw)
            if resize:
                self._resize(old, w, h)
            return
        self._image_handle = self.scene.add_image(
            "/image",
            rgb,
            render_width=float(w),
            render_height=float(h),
            format="jpeg",
            jpeg_quality=jpeg_quality,
            position=image_node_position(w, h),
            cast_shadow=False,
            receive_shadow=False,
        )

    @staticmethod
    def _resize(handle: Any, w: int, h: int) -> None:
        """The mounted photo node spans a photo of another size. Sent after the photo's bytes,
        so the page, which holds viser's queue from those bytes on until they are decoded,
        applies the new plane with the new photo, never the old photo stretched."""
        handle.render_width, handle.render_height = float(w), float(h)
        handle.position = image_node_position(w, h)

    def _preview_first(self, handle: Any, rgb: np.ndarray) -> bool:
        """Send the photo's preview now and keep ``rgb`` for :meth:`finish_image`; False when
        the photo is too small for a preview (or will not encode): then it goes whole."""
        small = preview_of(rgb)
        if small is None:
            return False
        import cv2

        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                                [int(cv2.IMWRITE_JPEG_QUALITY), PREVIEW_QUALITY])
        if not ok:
            return False
        self._send_preview(handle, jpeg.tobytes())
        self._full = rgb
        return True

    def _send_preview(self, handle: Any, jpeg: bytes) -> None:
        """The node's bytes, the preview's, stretched over the same plane. One update of
        ``_data`` and ``_format`` together: viser's buffer keeps the newest update per set of
        props, so the full texture's ``_data`` update that follows cannot replace this one
        before it has gone out."""
        from viser import _messages

        self.scene._queue_scene_message(_messages.SceneNodeUpdateMessage(handle.name, {"_data": jpeg, "_format": "jpeg"}))

    def finish_image(self) -> bool:
        """After a preview: what was queued goes out now, then the full texture (True if sent)."""
        rgb, self._full = self._full, None
        if rgb is None or self._image_handle is None:
            return False
        self.client.flush()
        self._image_handle.image = rgb
        return True

    def clear_image(self) -> None:
        self.scene.remove_by_name("/image")
        self._image_handle = None
        self._full = None

    def clear(self) -> None:
        self.scene.remove_by_name("/fruits")
        self.scene.remove_by_name("/proposals")
        self._live.clear()
        self._fruit_count = 0
        self._proposals_drawn = set()

    def _keep(self, name: str) -> None:
        if self._touched is not None:
            self._touched.add(name)

    def _lines(self, name: str, points: np.ndarray, colour: tuple[int, int, int], thickness: float) -> Any:
        h = self._live.get(name)
        self._keep(name)
        if h is not None and h.points.shape == points.shape:
            h.points = points
            # one colour, as add_line_segments sent it: viser's browser side draws per-vertex
            # uint8 colours as white (the drag preview's yellow box was white)
            h.colors = np.asarray(colour, np.uint8)
            h.thickness = thickness
            return h
        h = self.scene.add_line_segments(name, points, colour, thickness=thickness, thickness_units="screen")
        self._live[name] = h
        return h

    def _label(self, name: str, text: str, position: tuple[float, float, float], anchor: str) -> Any:
        h = self._live.get(name)
        self._keep(name)
        if h is not None:
            h.text = text
            h.position = position
            return h
        h = self.scene.add_label(name, text, position=position, anchor=anchor)  # type: ignore[arg-type]
        self._live[name] = h
        return h

    def _drop(self, prefix: str) -> None:
        for name in [n for n in self._live if n == prefix or n.startswith(prefix + "/")]:
            del self._live[name]
        self.scene.remove_by_name(prefix)

    # -- fruits ----------------------------------------------------------------------------
    def draw(
        self,
        fruits: Sequence[Fruit],
        pose: PoseResult | None,
        opts: DrawOptions,
        proposals: Sequence[Fruit] = (),
        threshold: float = 0.0,
        selected_proposal: int | None = None,
    ) -> None:
        """Redraw everything (one batch, so the browser never shows half an update)."""
        shown = [(j, p) for j, p in enumerate(proposals) if confidence(p) >= threshold]
        with self.client.atomic():
            if not opts.visible or not self.in_place:
                self.clear()
                if not opts.visible:
                    return
                for i, fruit in enumerate(fruits):
                    self._draw_fruit(i, fruit, pose, opts)
                for j, prop in shown:
                    self._draw_proposal(j, prop, j == selected_proposal)
                self._fruit_count, self._proposals_drawn = len(fruits), {j for j, _ in shown}
            else:
                self._redraw(fruits, pose, opts, shown, selected_proposal)

    def _redraw(self, fruits: Sequence[Fruit], pose: PoseResult | None, opts: DrawOptions,
                shown: Sequence[tuple[int, Fruit]], selected_proposal: int | None) -> None:
        """Fruits and proposals drawn over the nodes already there: those drawn again are
        updated in place, those of fruits (proposals) gone are removed with their node, the
        rest one by one."""
        self._touched = set()
        try:
            for i, fruit in enumerate(fruits):
                self._draw_fruit(i, fruit, pose, opts)
            for j, prop in shown:
                self._draw_proposal(j, prop, j == selected_proposal)
        finally:
            touched, self._touched = self._touched, None
        for i in range(len(fruits), self._fruit_count):
            self._drop(f"/fruits/{i}")
        drawn = {j for j, _ in shown}
        for j in self._proposals_drawn - drawn:
            self._drop(f"/proposals/{j}")
        self._fruit_count, self._proposals_drawn = len(fruits), drawn
        for name in [n for n in self._live if n not in touched]:
            self._live.pop(name).remove()

    def _node(self, name: str, add: Callable[[], Any], target: Target | None, **props: Any) -> Any:
        """The live node of that name with ``props`` (and its position) assigned (viser sends
        only what changed), else ``add()``'s, a handle bound to ``target`` unless it is None."""
        h = self._live.get(name)
        if h is None:
            h = add()
            if target is None:
                self._live[name] = h
            else:
                self._bind_drag(h, target)
        else:
            for k, v in props.items():
                setattr(h, k, v)
        self._keep(name)
        return h

    def _radius(self, opts: DrawOptions, px: float = 6.0) -> float:
        return px / max(opts.screen_scale, 1e-3)

    def _draw_fruit(self, i: int, fruit: Fruit, pose: PoseResult | None, opts: DrawOptions) -> None:
        sel = opts.selected == i
        b = fruit.box
        base = f"/fruits/{i}"
        colour = SELECTED if sel else (FRONT if fruit.orientation is Orientation.front else BACK)
        self._lines(f"{base}/box", _rect_segments(b.x1, b.y1, b.x2, b.y2), colour, 3.0 if sel else 2.0)
        for which, col in (("stem", STEM), ("navel", NAVEL)):
            kp = getattr(fruit, which)
            if kp is None:
                continue
            r = self._radius(opts, 7.0 if sel else 5.0)
            # visible: a filled disc; occluded: a hollow dashed ring (the faint fill is only
            # there so the point can still be grabbed and dragged)
            name, opacity, at = f"{base}/{which}", None if kp.visible else OCCLUDED_FILL_OPACITY, (kp.x, kp.y, 2 * OVERLAY_Z)
            self._node(name, lambda: self.scene.add_icosphere(
                name, radius=r, color=col, subdivisions=2, opacity=opacity, position=at,
                cast_shadow=False, receive_shadow=False,
            ), ("kp", i, which), radius=r, color=col, opacity=opacity, position=at)
            if not kp.visible:
                self._lines(f"{base}/{which}_ring", ring_segments(kp.x, kp.y, RING_SCALE * r, 2 * OVERLAY_Z), col, 2.5)
        if sel:
            corners = [(b.x1, b.y1), (b.x2, b.y1), (b.x2, b.y2), (b.x1, b.y2)]
            for k, (x, y) in enumerate(corners):
                name, scale, at = f"{base}/corner{k}", self._radius(opts, 9.0), (x, y, 2 * OVERLAY_Z)
                self._node(name, lambda: self.scene.add_box(
                    name, color=HANDLE, dimensions=(1.0, 1.0, 1.0), scale=scale, position=at,
                    cast_shadow=False, receive_shadow=False,
                ), ("corner", i, k), scale=scale, position=at)
            name, scale = f"{base}/centre", self._radius(opts, 14.0)
            at = ((b.x1 + b.x2) / 2, (b.y1 + b.y2) / 2, 2 * OVERLAY_Z)
            self._node(name, lambda: self.scene.add_box(
                name, color=HANDLE, dimensions=(1.0, 1.0, 0.2), wireframe=True, scale=scale, position=at,
                cast_shadow=False, receive_shadow=False,
            ), ("centre", i, 0), scale=scale, position=at)
        if pose is not None and i < len(pose) and (sel or opts.pose_all):
            self._draw_pose(base, i, fruit, pose, opts)
        elif pose is not None and i < len(pose) and pose.status_names[i] not in ("ok", "missing_keypoint"):
            self._label(f"{base}/label", f"#{i + 1} ⚠ {pose.status_names[i]}", (b.x1, b.y1, OVERLAY_Z), "bottom-left")

    def _draw_pose(self, base: str, i: int, fruit: Fruit, pose: PoseResult, opts: DrawOptions, k: int | None = None) -> None:
        """Fruit ``i``'s pose; ``k`` is its row in ``pose`` when that is not ``i``."""
        label_i, i = i, (i if k is None else k)
        status = pose.status_names[i]
        b = fruit.box
        self._label(f"{base}/label", f"#{label_i + 1} {pose_line(pose, i)}", (b.x1, b.y1, OVERLAY_Z), "bottom-left")
        if status == "missing_keypoint":
            self._drop(f"{base}/pose")
            return
        ring = ellipse_polylines(_one(pose, i), points=72)[0]
        self._lines(f"{base}/pose/ellipse", _loop_segments(ring), WARN if status != "ok" else (255, 255, 255), 1.5)
        s, n = fruit.stem, fruit.navel
        if s is not None and n is not None:
            seg = np.array([[[s.x, s.y, OVERLAY_Z], [n.x, n.y, OVERLAY_Z]]], dtype=np.float32)
            self._lines(f"{base}/pose/sn", seg, (255, 255, 255), 2.0)
        d = np.asarray(pose.axis[i], dtype=np.float64)
        semi_minor = float(pose.b[i])
        semi_major = opts.m * semi_minor  # the 3D spheroid: B = b (silhouette minor), A = m·B
        if semi_minor <= 0 or not np.isfinite(d).all() or np.linalg.norm(d) < 1e-9:
            self._drop(f"{base}/pose/axis")
            self._drop(f"{base}/pose/spheroid")
            return
        # The spheroid sits on the photo, centred on the fruit's centre in the image plane, so
        # seen from the top it covers the fitted ellipse inside the box; the photo hides its
        # back half. The arrow (stem → navel) is drawn on the half in front of the photo and
        # stops short of the keypoint it points at, so it never covers that marker.
        centre = np.array([pose.center[i, 0], pose.center[i, 1], 0.0])
        colour = FRONT if fruit.orientation is Orientation.front else BACK
        ends = _arrow_ends(centre, d, semi_major, fruit, self._radius(opts, 7.0 if opts.selected == label_i else 5.0)
                           + ARROW_GAP_PX / max(opts.screen_scale, 1e-3))
        radii = dict(shaft_radius=max(1.0, 0.03 * semi_minor), head_radius=max(2.5, 0.08 * semi_minor),
                     head_length=max(6.0, 0.2 * semi_minor))
        name = f"{base}/pose/axis"
        h = self._live.get(name)
        self._keep(name)
        if ends is not None:  # a short stretch gets a short head
            radii["head_length"] = min(radii["head_length"], 0.5 * float(np.linalg.norm(ends[0, 1] - ends[0, 0])))
        if ends is None:
            self._drop(name)
        elif h is not None:
            h.points = ends
            for k, v in radii.items():
                setattr(h, k, v)
        else:
            self._live[name] = self.scene.add_arrows(name, ends, (255, 255, 255), **radii)
        name = f"{base}/pose/spheroid"
        h = self._live.get(name)
        self._keep(name)
        scale = (semi_major, semi_minor, semi_minor)
        if h is not None:
            h.scale, h.wxyz, h.position, h.color = scale, _rotation_x_to(d), tuple(centre), colour
        else:
            self._live[name] = self.scene.add_icosphere(
                name, radius=1.0, color=colour, subdivisions=3, opacity=0.22, scale=scale,
                wxyz=_rotation_x_to(d), position=tuple(centre), cast_shadow=False, receive_shadow=False,
            )

    def _draw_proposal(self, j: int, fruit: Fruit, selected: bool) -> None:
        b = fruit.box
        base = f"/proposals/{j}"
        self._lines(f"{base}/box", _rect_segments(b.x1, b.y1, b.x2, b.y2, 1.5 * OVERLAY_Z), PROPOSAL, 3.0 if selected else 1.5)
        conf = "" if fruit.confidence is None else f" {fruit.confidence:.2f}"
        self._label(f"{base}/label", f"proposal {j + 1}{conf} {fruit.orientation.value}", (b.x1, b.y2, OVERLAY_Z), "top-left")
        for which in ("stem", "navel"):
            kp = getattr(fruit, which)
            if kp is not None:
                name, at = f"{base}/{which}", (kp.x, kp.y, 1.5 * OVERLAY_Z)
                self._node(name, lambda: self.scene.add_icosphere(
                    name, radius=3.0, color=PROPOSAL, subdivisions=1, position=at, cast_shadow=False, receive_shadow=False,
                ), None, position=at)

    # -- live drag feedback (no rebuild: the dragged node must survive the gesture) -------------
    def preview(self, i: int, fruit: Fruit, pose: PoseResult | None, opts: DrawOptions) -> None:
        """Move fruit ``i``'s handles in place while it is dragged; ``pose`` is its 1-row pose."""
        with self.client.atomic():
            base = f"/fruits/{i}"
            b = fruit.box
            self._lines(f"{base}/box", _rect_segments(b.x1, b.y1, b.x2, b.y2), SELECTED, 3.0)
            for which in ("stem", "navel"):
                kp = getattr(fruit, which)
                h = self._live.get(f"{base}/{which}")
                if kp is not None and h is not None:
                    h.position = (kp.x, kp.y, 2 * OVERLAY_Z)
                    if f"{base}/{which}_ring" in self._live:
                        r = RING_SCALE * self._radius(opts, 7.0)
                        self._lines(f"{base}/{which}_ring", ring_segments(kp.x, kp.y, r, 2 * OVERLAY_Z), STEM if which == "stem" else NAVEL, 2.5)
            corners = [(b.x1, b.y1), (b.x2, b.y1), (b.x2, b.y2), (b.x1, b.y2)]
            for k, (x, y) in enumerate(corners):
                h = self._live.get(f"{base}/corner{k}")
                if h is not None:
                    h.position = (x, y, 2 * OVERLAY_Z)
            h = self._live.get(f"{base}/centre")
            if h is not None:
                h.position = ((b.x1 + b.x2) / 2, (b.y1 + b.y2) / 2, 2 * OVERLAY_Z)
            if pose is not None and len(pose) == 1:
                self._draw_pose(base, i, fruit, pose, opts, k=0)

    def _bind_drag(self, handle: Any, target: Target) -> None:
        self._live[handle.name] = handle

        async def _drag(event: Any) -> None:  # async: runs in order on the loop, only posts
            self.on_drag(target, event)

        handle.on_drag("left")(_drag)


def _arrow_ends(centre: np.ndarray, d: np.ndarray, semi_major: float, fruit: Fruit, gap: float) -> np.ndarray | None:
    """The visible stretch of the 3D axis, as (1, 2, 3) arrow end points, or None.

    A front fruit's navel end points toward the viewer (``d_z < 0``): the arrow runs from the
    centre toward the navel. A back fruit's stem end is the one in front: the arrow runs from
    the stem side to the centre. Either way its projection ends ``gap`` image px before the
    keypoint marker it would otherwise cover.
    """
    d = d / (np.linalg.norm(d) or 1.0)
    front = d[2] <= 0
    kp = fruit.navel if front else fruit.stem
    dxy = float(np.hypot(d[0], d[1]))
    reach = 1.25 * semi_major  # along d, as before
    if dxy > 1e-6 and kp is not None:
        along = ((kp.x - centre[0]) * d[0] + (kp.y - centre[1]) * d[1]) / dxy  # signed 2D distance to the marker
        along = along if front else -along
        reach = min(reach, (along - gap) / dxy) if along > gap else 0.0
    if reach * max(dxy, abs(d[2])) < 2.0:
        return None
    a, b = (centre, centre + reach * d) if front else (centre - reach * d, centre)
    return np.stack([a, b])[None].astype(np.float32)


def _one(pose: PoseResult, i: int) -> PoseResult:
    """A one-fruit view of a PoseResult (ellipse_polylines works on whole results)."""
    fields = {k: getattr(pose, k)[i : i + 1] for k in pose.__dataclass_fields__}
    return PoseResult(**fields)
