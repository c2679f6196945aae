"""Every frequent action, once: its label, what it does, and its hotkeys.

Panels make buttons from these and :func:`register_hotkeys` binds the keys through viser's
command palette (``client.gui.add_command``; Ctrl/Cmd+K lists them all). ``static/help.md``
documents the same table; a test keeps the two in step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from . import edits

if TYPE_CHECKING:
    from .session import Session


@dataclass(frozen=True)
class Action:
    label: str
    run: Callable[["Session"], Any]
    #: (key, modifier) pairs in viser's HotkeyKey / KeyModifier spelling.
    keys: tuple[tuple[str, str | None], ...] = ()
    description: str = ""
    icon: str | None = field(default=None)


def _tool(name: str) -> Callable[["Session"], Any]:
    return lambda s: s.interaction.set_tool(name)


def _select_next(s: "Session") -> None:
    if s.fruits:
        s.select(0 if s.selected is None else (s.selected + 1) % len(s.fruits))


def _accept_selected(s: "Session") -> None:
    """The selected proposal, else the most confident one shown: after a model run, Enter,
    Enter, … takes the proposals best first (each named as it goes; Ctrl+Z undoes one)."""
    if s.selected_proposal is not None:
        s.accept_proposals([s.selected_proposal])
        return
    shown = s.visible_proposals()
    if not shown:
        s.notify("No proposal", "No proposal above the confidence threshold on this image "
                                "(Run model on this image, or lower the threshold in Pre-annotate).")
        return
    j = max(shown, key=lambda k: edits.confidence(s.proposals[k]))
    p = s.proposals[j]
    if s.accept_proposals([j]):
        conf = f" {p.confidence:.2f}" if p.confidence is not None else ""
        left = len(shown) - 1
        s.notify("Accepted", f"proposal {j + 1}{conf} {p.orientation.value}, the most confident; "
                 + (f"Enter takes the next ({left} left)." if left else "none left above the threshold."))


def _toggle_pose_all(s: "Session") -> None:
    s.pose_all = not s.pose_all
    s.refresh_fruits()


def _toggle_overlays(s: "Session") -> None:
    s.overlays_visible = not s.overlays_visible
    s.refresh_fruits()


def _image_actions() -> Any:
    from . import image_actions

    return image_actions


def _deselect(s: "Session") -> None:
    s.selected_proposal = None
    s.interaction.set_tool("edit")
    s.select(None)


ACTIONS: dict[str, Action] = {
    "prev": Action("Previous", lambda s: s.step(-1), (("A", None), ("arrowleft", None)), "previous image in the filter"),
    "next": Action("Next", lambda s: s.step(1), (("D", None), ("arrowright", None)), "next image in the filter"),
    "next_todo": Action("Next unlabelled", lambda s: s.next_needing_work(), (("U", None),),
                        "next image nobody has labelled (flagged images and your skips passed by)"),
    "no_fruit": Action("Done, no fruit", lambda s: _image_actions().mark_no_fruit(s), (("G", None),),
                       "you looked: this image has no fruit (labelled, exported as a background image)"),
    "next_uncertain": Action("Most doubtful next", lambda s: s.next_ranked("uncertainty"), (("M", None),),
                             "the unlabelled image the model is least sure of (Rank images first)"),
    "next_qc": Action("Next label to check", lambda s: s.next_ranked("qc"), (("Q", None),),
                      "the labelled image whose labels the model disagrees with most"),
    "tool_box": Action("Box tool", _tool("box"), (("B", None),), "drag a rectangle to draw a fruit's box"),
    "tool_stem": Action("Stem tool", _tool("stem"), (("S", None),), "click to place the stem"),
    "tool_navel": Action("Navel tool", _tool("navel"), (("N", None),), "click to place the navel"),
    "tool_edit": Action("Select tool", _tool("edit"), (("E", None),), "click selects; drag orbits the view"),
    "deselect": Action("Deselect", _deselect, (("escape", None),), "drop the selection, Select tool"),
    "select_next": Action("Next fruit", _select_next, (("tab", None),), "select the next fruit"),
    "flip": Action("Front/back", lambda s: s.edit_selected(edits.toggle_orientation), (("F", None),),
                   "toggle the selected fruit's orientation"),
    "stem_vis": Action("Stem visible/occluded", lambda s: s.edit_selected(lambda fr, i: edits.toggle_visible(fr, i, "stem")),
                       (("1", None),), "toggle the stem's visibility flag"),
    "navel_vis": Action("Navel visible/occluded", lambda s: s.edit_selected(lambda fr, i: edits.toggle_visible(fr, i, "navel")),
                        (("2", None),), "toggle the navel's visibility flag"),
    "delete": Action("Delete fruit", lambda s: s.edit_selected(edits.delete), (("delete", None), ("backspace", None)),
                     "delete the selected fruit"),
    "copy_prev": Action("Copy previous", lambda s: s.copy_previous(), (("R", None),),
                        "copy your fruits from the previous labelled image"),
    "undo": Action("Undo", lambda s: s.undo(), (("Z", "cmd/ctrl"),), "undo (every revision is kept)"),
    "redo": Action("Redo", lambda s: s.redo(), (("Y", "cmd/ctrl"), ("Z", "cmd/ctrl+shift")), "redo"),
    "pose_all": Action("Pose for all", _toggle_pose_all, (("P", None),), "show the pose of every fruit, not just the selected"),
    "overlays": Action("Hide/show overlays", _toggle_overlays, (("H", None),), "hide or show every overlay"),
    "fit": Action("Fit view", lambda s: s.reset_view(), (("V", None),), "top-down view, whole image"),
    "frame": Action("Frame fruit", lambda s: s.frame_selected(), (("C", None),),
                    "zoom onto the selected fruit (or proposal)"),
    "one_to_one": Action("1:1 view", lambda s: s.reset_view(scale=1.0), (("0", None),), "top-down, one image pixel per screen pixel"),
    "accept": Action("Accept proposal", _accept_selected, (("enter", None),), "accept the selected proposal as yours (none selected: the most confident)"),
    "accept_all": Action("Accept all ≥ threshold", lambda s: s.accept_proposals(s.visible_proposals()), (("K", None),),
                         "accept every proposal at or above the threshold"),
    "reject_all": Action("Reject proposals", lambda s: s.set_proposals([]), (("X", None),), "discard this image's proposals"),
}


def key_text(key: str, modifier: str | None) -> str:
    k = {"arrowleft": "←", "arrowright": "→", "escape": "Esc", "delete": "Del", "backspace": "Backspace",
         "tab": "Tab", "enter": "Enter"}.get(key, key)
    return f"{modifier.replace('cmd/ctrl', 'Ctrl')}+{k}".replace("+shift+", "+Shift+") if modifier else k


def register_hotkeys(session: "Session") -> list[Any]:
    handles = []
    for name, act in ACTIONS.items():
        for key, mod in act.keys:
            cmd = session.client.gui.add_command(f"{act.label} ({key_text(key, mod)})", description=act.description,
                                                 hotkey=key, modifier=mod)
            cmd.on_trigger(session.handler(lambda _e, n=name: run_action(session, n), user_only=False))
            handles.append(cmd)
    return handles


def run_action(session: "Session", name: str) -> None:
    ACTIONS[name].run(session)
