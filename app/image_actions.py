"""What a labeller says about the whole image (done with no fruit, flag, skip, comment) and
the check before leaving it (a fruit left with only a box).

The store keeps it all (``dfpe.store.flags``); this module only turns a tab's state into
those calls and says what happened.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from dfpe.errors import ConflictError
from dfpe.schema import Fruit

if TYPE_CHECKING:
    from .session import Session


def box_only(fruits: Sequence[Fruit]) -> list[int]:
    """Indices of the fruits that have a box and neither stem nor navel (no pose, no keypoints to train on)."""
    return [i for i, f in enumerate(fruits) if f.stem is None and f.navel is None]


def box_only_text(fruits: Sequence[Fruit]) -> str:
    idx = box_only(fruits)
    names = ", ".join(f"#{i + 1}" for i in idx)
    return f"fruit {names} has only a box (no stem, no navel)" if len(idx) == 1 else \
        f"fruits {names} have only a box (no stem, no navel)"


def blind(s: "Session", image_id: int) -> bool:
    """Whether this tab is in a blind pass of the image: then nothing of others' work on it
    (their "no fruit", their comments, who labelled it, how many fruits) is sent to it."""
    return s.blind_pending(image_id)


def author(s: "Session") -> str:
    """Who writes a note: the signed-in user, else the annotator name the tab chose."""
    user = getattr(s.identity, "user", None)
    return user or s.annotator or ""


def hold_before_leaving(s: "Session") -> bool:
    """True (and say why) the first time a labeller tries to leave an image where a fruit has
    only a box; the same move again goes on. Once per image and revision: a later edit that
    leaves a box alone again is pointed out again."""
    if s.image is None or not s.annotator:
        return False
    idx = box_only(s.fruits)
    if not idx:
        return False
    key = (s.image.id, s.head_id)
    if getattr(s, "_leave_warned", None) == key:
        return False
    s._leave_warned = key  # type: ignore[attr-defined]
    s.select(idx[0])
    s.notify("Fruit without keypoints", f"{s.image.name}: {box_only_text(s.fruits)}. Place its stem (S) and "
             "navel (N), delete it (Del), or press the same key again to move on.", seconds=8.0)
    return True


def mark_no_fruit(s: "Session") -> None:
    """"Done, no fruit" on this image for this annotator (refused while fruits are on it)."""
    if not s.require_annotator() or s.image is None:
        return
    if s.fruits:
        raise ValueError(f"{len(s.fruits)} fruit(s) on this image: delete them (Del) before marking it "
                         "done with no fruit")
    try:
        s.project.mark_no_fruit(s.image.id, s.annotator, base_revision_id=s.head_id, author=author(s))
    except ConflictError:
        s.notify("Reloaded", "This image was changed in another window under your name; press again.")
    s._load_head()
    s.image = s.project.image(s.image.id)  # its state moved on
    s.refresh_fruits(redraw_panels=False)
    s.emit("on_image")
    s.notify("Done, no fruit", f"{s.image.name}: marked as looked at, with no fruit. U goes on to the next "
             "unlabelled image.")


def flag(s: "Session", reason: str) -> None:
    if s.image is None:
        return
    s.project.flag_image(s.image.id, reason, author(s))
    s.emit("on_image")
    s.notify("Flagged", f"{s.image.name}: {reason.strip()}. Next unlabelled (U) passes it by for everyone.")


def unflag(s: "Session") -> None:
    if s.image is None:
        return
    if not s.project.unflag_image(s.image.id, author(s)):
        raise ValueError("this image has no flag to clear")
    s.emit("on_image")


def skip(s: "Session", reason: str) -> None:
    if not s.require_annotator() or s.image is None:
        return
    s.project.skip_image(s.image.id, s.annotator, reason, author(s))
    s.emit("on_image")
    s.notify("Skipped", f"{s.image.name}: left to others ({reason.strip()}).")


def unskip(s: "Session") -> None:
    if not s.require_annotator() or s.image is None:
        return
    if not s.project.unskip_image(s.image.id, s.annotator, author(s)):
        raise ValueError("you have not skipped this image")
    s.emit("on_image")


def comment(s: "Session", text: str) -> None:
    if s.image is None:
        return
    if not author(s):
        raise ValueError("choose your name before commenting")
    s.project.add_comment(s.image.id, author(s), text)
    s.emit("on_image")
