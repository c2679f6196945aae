"""Drawing the versions under review (A's fruit, B's fruit, a proposal, an edit) over the
photo, each in its own colour with its pose: box, keypoints (wireframe when occluded), the
fitted ellipse, the stem–navel line and a roll/yaw label. Numbers come from dfpe.geometry.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from app.labels import pose_line
from app.view import OVERLAY_Z
from dfpe.geometry import ellipse_polylines, pose_of_fruits
from dfpe.schema import Fruit

#: Distinct from the editor's own colours (front green, back orange, selection yellow).
COLOUR_A = (0, 200, 255)
COLOUR_B = (255, 40, 200)
COLOUR_EDIT = (255, 255, 0)
COLOUR_CONTEXT = (120, 170, 200)
Z = 1.8 * OVERLAY_Z  # in front of the annotator's own overlay


def _segments(points: np.ndarray, closed: bool) -> np.ndarray:
    p = np.concatenate([points, np.full((len(points), 1), Z)], axis=1).astype(np.float32)
    q = np.roll(p, -1, axis=0) if closed else p[1:]
    return np.stack([p[: len(q)], q], axis=1)


def draw_versions(
    session: Any,
    root: str,
    versions: Sequence[tuple[str, Fruit | None, tuple[int, int, int]]],
    context: Sequence[Fruit] = (),
) -> None:
    """Replace everything under ``root`` with these labelled versions (one atomic update)."""
    scene = session.client.scene
    st = session.settings()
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
                if kp is None:
                    continue
                scene.add_icosphere(f"{base}/{name}", radius=4.0, color=colour, subdivisions=2,
                                    wireframe=not kp.visible, opacity=None if kp.visible else 0.6,
                                    position=(kp.x, kp.y, 1.2 * Z), cast_shadow=False, receive_shadow=False)
            pose = pose_of_fruits([fruit], m=st.m, pixel_sigma=st.pixel_sigma)
            status = pose.status_names[0]
            scene.add_label(f"{base}/label", f"{label}: {fruit.orientation.value} · {pose_line(pose, 0)}",
                            position=(b.x1, b.y1 - 4 - 18 * k, Z), anchor="bottom-left")
            if status == "missing_keypoint":
                continue
            ring = ellipse_polylines(pose, points=72)[0]
            scene.add_line_segments(f"{base}/ellipse", _segments(ring, True), colour, thickness=1.2,
                                    thickness_units="screen")
            if fruit.stem is not None and fruit.navel is not None:
                sn = np.array([[fruit.stem.x, fruit.stem.y], [fruit.navel.x, fruit.navel.y]])
                scene.add_line_segments(f"{base}/axis", _segments(sn, False), colour, thickness=2.0,
                                        thickness_units="screen")


def clear(session: Any, root: str) -> None:
    session.client.scene.remove_by_name(root)
