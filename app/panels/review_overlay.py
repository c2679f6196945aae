"""Drawing the versions under review (A's fruit, B's fruit, a proposal, an edit) over the
photo, each in its own colour with its pose: box, keypoints, the fitted ellipse, the
stem–navel line and a roll/yaw label. Numbers come from dfpe.geometry.

Keypoints read the same for every version: the stem is a square, the navel a disc, filled in
the editor's stem red / navel blue when visible, a hollow dashed outline when occluded; the
version's own colour rings each marker, so A's stem, A's navel, B's stem and B's navel are
four different marks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from app.labels import pose_line
from app.markers import ring_segments, square_segments
from app.overlay import NAVEL, STEM
from app.view import OVERLAY_Z
from dfpe.geometry import ellipse_polylines, pose_of_fruits
from dfpe.schema import Fruit

#: Distinct from the editor's own colours (front green, back orange, selection yellow).
COLOUR_A = (0, 200, 255)
COLOUR_B = (255, 40, 200)
COLOUR_EDIT = (255, 255, 0)
COLOUR_CONTEXT = (120, 170, 200)
Z = 1.8 * OVERLAY_Z  # in front of the annotator's own overlay
#: Marker half-size in screen px (the version's outline ring sits just outside it).
MARKER_PX = 6.0
LEGEND = "■ stem · ● navel — filled: visible, dashed outline: occluded"


def _segments(points: np.ndarray, closed: bool) -> np.ndarray:
    p = np.concatenate([points, np.full((len(points), 1), Z)], axis=1).astype(np.float32)
    q = np.roll(p, -1, axis=0) if closed else p[1:]
    return np.stack([p[: len(q)], q], axis=1)


def draw_versions(
    session: Any,
    root: str,
    versions: Sequence[tuple[str, Fruit | None, tuple[int, int, int]]],
    context: Sequence[Fruit] = (),
    stack_labels: bool = True,
) -> None:
    """Replace everything under ``root`` with these labelled versions (one atomic update);
    ``stack_labels`` False when the versions are different fruits (their labels need no offset)."""
    scene = session.client.scene
    st = session.settings()
    scale = max(_scale(session), 1e-3)
    _drawn(session, root, scale, lambda: draw_versions(session, root, versions, context, stack_labels))
    r = MARKER_PX / scale
    with session.client.atomic():
        scene.remove_by_name(root)
        for j, f in enumerate(context):
            b = f.box
            box = np.array([[b.x1, b.y1], [b.x2, b.y1], [b.x2, b.y2], [b.x1, b.y2]])
            scene.add_line_segments(f"{root}/context/{j}", _segments(box, True), COLOUR_CONTEXT, thickness=1.0,
                                    thickness_units="screen")
        for k, (label, fruit, colour) in enumerate(versions):
            if fruit is None:
                continue
            base = f"{root}/v{k}"
            b = fruit.box
            box = np.array([[b.x1, b.y1], [b.x2, b.y1], [b.x2, b.y2], [b.x1, b.y2]])
            scene.add_line_segments(f"{base}/box", _segments(box, True), colour, thickness=2.5, thickness_units="screen")
            for name in ("stem", "navel"):
                kp = getattr(fruit, name)
                if kp is not None:
                    _draw_keypoint(scene, f"{base}/{name}", name, kp.x, kp.y, kp.visible, colour, r)
            pose = pose_of_fruits([fruit], m=st.m, pixel_sigma=st.pixel_sigma)
            status = pose.status_names[0]
            scene.add_label(f"{base}/label", f"{label}: {fruit.orientation.value} · {pose_line(pose, 0)}",
                            position=(b.x1, b.y1 - 4 - (18 * k if stack_labels else 0), Z), anchor="bottom-left")
            if status == "missing_keypoint":
                continue
            ring = ellipse_polylines(pose, points=72)[0]
            scene.add_line_segments(f"{base}/ellipse", _segments(ring, True), colour, thickness=1.2,
                                    thickness_units="screen")
            if fruit.stem is not None and fruit.navel is not None:
                sn = np.array([[fruit.stem.x, fruit.stem.y], [fruit.navel.x, fruit.navel.y]])
                scene.add_line_segments(f"{base}/axis", _segments(sn, False), colour, thickness=2.0,
                                        thickness_units="screen")


#: Redraw once the zoom differs this much from the one the markers were sized for.
RESCALE_TOLERANCE = 0.03
#: The session attribute holding root → (the scale its markers were sized for, how to draw it again).
_DRAWN = "_review_markers"


def _drawn(session: Any, root: str, scale: float, redraw: Callable[[], None]) -> None:
    """Remember how ``root`` was drawn. Markers are sized in image units for the zoom at draw
    time; the camera lands after that (a framing is a message to the browser, which reports
    back, and the user zooms), so on every camera report whose zoom differs from the one
    drawn for, the versions are drawn again and the markers are MARKER_PX on screen."""
    views: dict[str, tuple[float, Callable[[], None]]] | None = getattr(session, _DRAWN, None)
    if views is None:
        views = {}
        setattr(session, _DRAWN, views)

        async def _moved(_camera: Any) -> None:  # on the event loop: only queue the work
            if not session.closed:
                session.worker.post(session._guarded, lambda _e: _rescale(session), True, key="review-markers")

        session.client.camera.on_update(_moved)
    views[root] = (scale, redraw)


def _rescale(session: Any) -> None:
    now = max(_scale(session), 1e-3)
    for scale, redraw in list(getattr(session, _DRAWN, {}).values()):
        if abs(now / scale - 1.0) > RESCALE_TOLERANCE:
            redraw()


def _scale(session: Any) -> float:
    try:
        return float(session.screen_scale())
    except Exception:  # noqa: BLE001 - no camera report yet
        return 1.0


def _dashed(segments: np.ndarray, pieces: int = 3) -> np.ndarray:
    """Each segment cut into ``2 * pieces - 1`` parts, every other one kept (a dashed outline)."""
    t = np.linspace(0.0, 1.0, 2 * pieces)
    a, b = segments[:, 0, :], segments[:, 1, :]
    q = a[:, None, :] + (b - a)[:, None, :] * t[None, :, None]  # (n, 2p, 3)
    return np.stack([q[:, 0::2], q[:, 1::2]], axis=2).reshape(-1, 2, 3).astype(np.float32)


def _draw_keypoint(scene: Any, name: str, which: str, x: float, y: float, visible: bool,
                   colour: tuple[int, int, int], r: float) -> None:
    """One keypoint: its shape (stem square, navel disc), its fill or dashed outline, and the
    version's colour round it."""
    fill = STEM if which == "stem" else NAVEL
    z = 1.2 * Z
    if which == "stem":
        if visible:
            scene.add_box(f"{name}/fill", color=fill, dimensions=(2 * r, 2 * r, 0.5), position=(x, y, z),
                          cast_shadow=False, receive_shadow=False)
        else:
            scene.add_line_segments(f"{name}/dashed", _dashed(square_segments(x, y, 1.2 * r, z)), fill,
                                    thickness=2.5, thickness_units="screen")
        scene.add_line_segments(f"{name}/ring", square_segments(x, y, 1.9 * r, z), colour, thickness=2.0,
                                thickness_units="screen")
        return
    if visible:
        scene.add_icosphere(f"{name}/fill", radius=r, color=fill, subdivisions=2, position=(x, y, z),
                            cast_shadow=False, receive_shadow=False)
    else:
        scene.add_line_segments(f"{name}/dashed", ring_segments(x, y, 1.3 * r, z), fill, thickness=2.5,
                                thickness_units="screen")
    scene.add_line_segments(f"{name}/ring", ring_segments(x, y, 1.9 * r, z, dashed=False), colour, thickness=2.0,
                            thickness_units="screen")


def clear(session: Any, root: str) -> None:
    getattr(session, _DRAWN, {}).pop(root, None)
    session.client.scene.remove_by_name(root)
