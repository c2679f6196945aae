"""One browser tab: who is annotating, which image, the fruits being edited, the view.

Everything a client sees is per client (``client.gui`` / ``client.scene``), so two annotators
never see each other's unsaved state. Every edit goes through :meth:`Session.commit`, which
saves a revision in the store before the next callback is looked at (the callbacks of one
client run one at a time on its :class:`~app.worker.SerialWorker`); a reload loses nothing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from dfpe.errors import ConflictError, DfpeError, ImageError
from dfpe.geometry import PoseResult, pose_of_fruits
from dfpe.schema import Fruit
from dfpe.store.models import QC_ABOVE
from dfpe.store.snapshot import ImageSnapshot

from . import actions, edits, framing, goto
from .image_list import QC_FILTER, image_list
from .adjust import ViewAdjust
from .overlay import DrawOptions, Overlay
from .view import CameraState, screen_scale
from .worker import SerialWorker

if TYPE_CHECKING:
    from .server import AnnotateApp

log = logging.getLogger("dfpe.app")
#: One debug line per save and per refused stale save (a load bench turns it on: bench.annotators).
save_log = logging.getLogger("dfpe.app.save")

#: Width the floating control panel covers on the right of the canvas (CSS px).
PANEL_PX = 430
LOCAL_STORAGE_NAME = "dfpe.annotator"
#: A narrow field of view: nearly orthographic, so the 3D pose overlay reads like the photo.
VIEW_FOV = math.radians(10.0)


class Session:
    def __init__(self, app: "AnnotateApp", client: Any, identity: Any = None) -> None:
        self.app = app
        self.client = client
        #: Who the gate let in (app.gate.Identity): the server's word, never the client's.
        self.identity = identity
        self.project = app.project
        self.worker = SerialWorker(f"client{client.client_id}", on_exit=self.project.db.release_thread)
        self.lock = threading.RLock()
        self.closed = False
        # who and where
        self.annotator: str | None = None
        self.filter = "all"
        self.image: Any = None  # dfpe.store.ImageRow
        self._shows = 0
        #: The shown image's store state while a switch to it is being drawn (see image_snapshot).
        self._snapshot: ImageSnapshot | None = None
        self.image_error: str | None = None
        self.index: int | None = None
        self.count = 0
        # what is being edited
        self.fruits: list[Fruit] = []
        self.head_id: int | None = None
        self.pose: PoseResult | None = None
        self.selected: int | None = None
        self.tool = "box"
        self.pose_all = False
        self.overlays_visible = True
        self.proposals: list[Fruit] = []
        self.selected_proposal: int | None = None
        self.threshold = 0.3
        #: Images each ranked walk ("uncertainty", "qc") has shown.
        self.ranked_seen: dict[str, set[int]] = {}
        # the second pass (DESIGN §7): kept here so that panels read it instead of each other
        self.review_mode = "off"  # "off" | "cross-verify" | "blind"
        self.blind_images: set[int] = set()  # blind passes started in this tab, not yet submitted
        self._review_view: Any = None  # the panel drawing the review overlay now
        # the view
        self._view_size: tuple[int, int] | None = None
        self.canvas = framing.CanvasSize()
        self.view_adjust = ViewAdjust()
        self.timings: dict[str, list[float]] = {}
        self.overlay = Overlay(client, self._post_drag)
        from .interaction import Interaction
        from .panels import build_panels

        self.interaction = Interaction(self)
        self.panels = build_panels(self)

    # -- callbacks --------------------------------------------------------------------------
    def handler(self, fn: Callable[..., Any], key: Any = None, user_only: bool = True) -> Callable[..., Any]:
        """A viser callback that queues ``fn(event)`` on this client's worker (never raises)."""

        async def _cb(event: Any = None) -> None:
            if self.closed:
                return
            if user_only and event is not None and getattr(event, "client", "n/a") is None:
                return  # a value the server itself assigned, not a user action
            self.worker.post(self._guarded, fn, event, key=key)

        return _cb

    def actor(self) -> Any:
        """Who acts for the audit log: the gate's user, this session, the peer address."""
        from dfpe.store.base import Actor

        ident = self.identity
        if ident is None:
            return Actor(self.annotator)
        return Actor(ident.user, session=f"{ident.sid}/{self.client.client_id}", peer=ident.peer)

    def _guarded(self, fn: Callable[..., Any], event: Any) -> None:
        from dfpe.store.base import acting_as

        if self.closed:
            return
        if not self._identity_holds():
            return
        with self.lock, acting_as(self.actor()):
            try:
                fn(event) if event is not None else fn()
            except (DfpeError, ValueError, ValidationError, PermissionError) as exc:
                log.info("client %s: refused: %s", self.client.client_id, exc)
                self.notify("Not done", _short(exc), error=True)
            except Exception:  # noqa: BLE001 - log, tell the user, keep serving
                log.exception("client %s: %s failed", self.client.client_id, getattr(fn, "__name__", fn))
                self.notify("Something went wrong", "The server logged the error; your saved work is safe.", error=True)

    def _identity_holds(self) -> bool:
        """A logged-out, removed or changed user's open page stops acting at its next callback."""
        gate = getattr(self.app, "gate", None)
        if self.identity is None or gate is None or gate.still_valid(self.identity):
            return True
        log.warning("client %s: %s's session is no longer valid: closed", self.client.client_id, self.identity.user)
        self.notify("Signed out", "Your session ended (logged out, or your account changed). Reload to log in.",
                    error=True)
        self.closed = True
        from .viser_hook import close_client

        try:
            self.client.flush()
            close_client(self.app.server, self.client.client_id)
        except Exception:  # noqa: BLE001
            log.debug("closing a gone client failed")
        return False

    def _post_drag(self, target: Any, event: Any) -> None:
        if self.closed:
            return
        key = ("drag", target) if getattr(event, "phase", "") == "update" else None
        self.worker.post(self._guarded, lambda e: self.interaction.on_drag(target, e), event, key=key)

    def run(self, fn: Callable[[], Any]) -> None:
        """Queue work for this client from outside a viser callback."""
        self.worker.post(self._guarded, lambda _e: fn(), True)

    def close(self) -> None:
        self.closed = True
        self.worker.close()
        for p in self.panels:
            try:
                p.on_close()
            except Exception:  # noqa: BLE001
                log.exception("panel %s close failed", type(p).__name__)

    # -- start-up ---------------------------------------------------------------------------
    def start(self) -> None:
        """Runs on the worker right after connect: the gate's user is the annotator; show their image."""
        from . import client_js

        client_js.install(self.client)
        if self.identity is not None:
            self.annotator = self.identity.user
            self.emit("on_identity")
        self.wait_camera()
        self._resuming = True  # until the browser says where it was, showing an image must not overwrite that
        threading.Thread(target=self._resume, name=f"resume{self.client.client_id}", daemon=True).start()
        self.show(self.listing().neighbour(None, 1))
        # what the answer is compared with (read on the worker, after this method: no race
        # with a tab that answers before the first image is up)
        self._first_shown = (self.image, self._shows)

    def _resume(self) -> None:
        """Off the worker (a tab that never answers must not hold up its first image): ask the
        browser for the image it showed last, then go there unless the user has moved on."""
        path = goto.stored_path(self.client, self.project, self.annotator)

        def land() -> None:
            self._resuming = False
            first, shows = getattr(self, "_first_shown", (None, -1))
            row = goto.row_of(self.project, path)
            if row is not None and self._shows == shows and (first is None or row.id != first.id):
                self.show(row)
            elif self.image is not None:
                goto.remember(self.client, self.project, self.annotator, self.image)

        if not self.closed:
            self.run(land)

    def wait_camera(self, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.closed:
            try:
                if self.client.camera.image_height > 0:
                    return True
            except AssertionError:
                pass
            time.sleep(0.02)
        return False

    def run_action(self, name: str) -> None:
        """Run one of :data:`app.actions.ACTIONS` (buttons and hotkeys alike)."""
        actions.run_action(self, name)

    # -- the second pass ----------------------------------------------------------------------
    def blind_pending(self, image_id: int) -> bool:
        """Whether this tab started a blind pass of the image and has not submitted it: until
        then nothing of anyone else's work on it is sent to this tab."""
        return self.review_mode == "blind" or image_id in self.blind_images

    def claim_review_view(self, panel: Any) -> None:
        """One review view at a time: ``panel`` takes the review overlay, and the panel that
        held it is told to let go (``release_review_view``)."""
        previous, self._review_view = self._review_view, panel
        if previous is not None and previous is not panel:
            previous.release_review_view()

    def drop_review_view(self, panel: Any) -> None:
        """``panel`` no longer draws the review overlay."""
        if self._review_view is panel:
            self._review_view = None

    def request_review(self, mode: str, whose: str | None = None) -> None:
        """Switch this tab's review mode from any panel (the review panel answers; a refusal
        reaches the user)."""
        for p in self.panels:
            p.on_review_request(mode, whose)

    # -- identity ---------------------------------------------------------------------------
    def set_annotator(self, name: str, remember: bool = True) -> None:
        name = (name or "").strip()
        if self.identity is not None and name != self.identity.user:
            raise PermissionError(f"you are signed in as {self.identity.user}; edits are saved under that name only")
        if not name or len(name) > 64 or name.lower() == "consensus" or any(c in name for c in "/\\\n\t"):
            raise ValueError("a name is 1–64 characters, without slashes, and not 'consensus'")
        self.annotator = name
        if remember:
            try:
                self.client.local_storage.set_item(LOCAL_STORAGE_NAME, name)
            except Exception:  # noqa: BLE001
                pass
        if self.image is not None:
            self._load_head()
            self.refresh_fruits()
        self.emit("on_identity")

    @property
    def role(self) -> str:
        return "admin" if self.identity is None else self.identity.role

    def may(self, needed: str) -> bool:
        from dfpe.store.users import may

        return may(self.role, needed)  # type: ignore[arg-type]

    def require_role(self, needed: str, what: str) -> None:
        """Refuse (a "Not done" message) what the signed-in user's role does not allow."""
        if not self.may(needed):
            raise PermissionError(f"{what} needs the {needed} role; you are signed in as "
                                  f"{self.annotator} ({self.role}). Ask an admin (dfpe users passwd … --role).")

    def require_annotator(self) -> bool:
        if self.annotator:
            return True
        self.notify("Who are you?", "Type your name in the Annotator box first; edits are saved under it.", error=True)
        return False

    # -- navigation -------------------------------------------------------------------------
    def show(self, row: Any, keep_selection: bool = False, index: int | None = None) -> None:
        """Switch to an image (None: the filter matched nothing); ``index``: its known position
        in the filter (else it is counted, which costs more deep in a big filter)."""
        t0 = time.perf_counter()
        self._shows += 1  # a navigation: a late resume answer must not take the user away from it
        self.image = row
        self.selected = None if not keep_selection else self.selected
        self.selected_proposal = None
        self.image_error = None
        if row is None:
            self.fruits, self.head_id, self.pose, self.proposals = [], None, None, []
            self.overlay.clear_image()
            self.overlay.clear()
            self.index, self.count = None, self.listing().count()
            self.emit("on_image")
            return
        walk = self.listing()
        self.count = walk.count()
        self.index = index if index is not None else walk.index_of(row.id)
        try:
            rgb = self.app.images.get(row.abs_path)
            if rgb.shape[0] <= 0:
                raise ImageError(row.abs_path, "empty image")
            self.overlay.show_image(self.view_adjust.apply(rgb), row.width, row.height, preview=True)
            self._fit_view(row.width, row.height)  # after the photo's bytes: the page applies both at once
        except ImageError as exc:
            self.image_error = f"{row.path}: {exc.reason}"
            log.warning("client %s: %s", self.client.client_id, self.image_error)
            self.overlay.clear_image()
            self._fit_view(row.width, row.height)
        self._snapshot = self.project.image_snapshot(row.id)  # one read that the panels share
        try:
            self._load_head()
            self._load_proposals()
            self.refresh_fruits(redraw_panels=False)
            self.emit("on_image")
        finally:
            self._snapshot = None
        self.timings.setdefault("show", []).append(time.perf_counter() - t0)
        t1 = time.perf_counter()
        if self.overlay.finish_image():  # a preview's full texture, after everything the switch shows
            self.timings.setdefault("show_full", []).append(time.perf_counter() - t1)
        if not getattr(self, "_resuming", False):
            goto.remember(self.client, self.project, self.annotator, row)
        nxt = walk.neighbour(row.id, 1)
        self.app.images.prefetch(None if nxt is None else nxt.abs_path)

    def step(self, step: int) -> None:
        walk = self.listing()
        if self.image is None:
            self.show(walk.neighbour(None, 1))
            self._say_if_unranked()
            return
        if self._hold_leaving():
            return
        row = walk.neighbour(self.image.id, step)
        if row is None:
            if not self._say_if_unranked():
                self.notify("End of the list", f"No {'next' if step > 0 else 'previous'} image in filter '{self.filter}'.")
            return
        # Carry the position: the neighbour before is one back; the one after is one on, unless
        # the current image has just left the filter (then the next one took its place).
        index = None
        if self.index is not None:
            here = walk.contains(self.image.id)
            index = self.index - 1 if step < 0 else self.index + (1 if here else 0)
        self.show(row, index=index)

    def next_needing_work(self) -> None:
        if self._hold_leaving():
            return
        start = self.image.id if self.image is not None else None
        row = self.project.next_to_label(start, self.annotator)  # flagged ones and my skips passed by
        if row is None:
            row = self.project.next_to_label(None, self.annotator)
        if row is None:
            self.notify("Nothing left", "Every image is labelled (or marked done with no fruit), flagged, or skipped by you.")
            return
        self.show(row)

    def _hold_leaving(self) -> bool:
        from .image_actions import hold_before_leaving

        return hold_before_leaving(self)

    def next_ranked(self, kind: str) -> None:
        """The next image of a model pass's ranking ("uncertainty": the most doubtful image
        still unlabelled; "qc": the labels the model disagrees with most), skipping those
        this walk has shown. QC lists only labels the model disagrees with (above QC_ABOVE),
        as the navigation's QC filter does."""
        name = self.app.model.name
        state = "unlabelled" if kind == "uncertainty" else None
        above = QC_ABOVE if kind == "qc" else None
        blind = (lambda _i: False)
        if kind == "qc":  # checking others' labels is review work, and a blind pass sees none of them
            self.require_role("reviewer", "checking labels")
            blind = self.blind_pending
        seen = self.ranked_seen.setdefault(kind, set())
        offset = 0
        while rows := self.project.image_scores(kind, name, limit=50, offset=offset, state=state, above=above):
            for r in rows:
                if r.image_id not in seen and (self.image is None or r.image_id != self.image.id) and not blind(r.image_id):
                    seen.add(r.image_id)
                    self.show(self.project.image(r.image_id))
                    what = r.detail.get("reason") or ", ".join(sorted({d["kind"] for d in r.detail.get("disagreements", [])}))
                    self.notify("Most doubtful next" if kind == "uncertainty" else "Label check",
                                f"{self.image.name}: score {r.score:.2f}" + (f" ({what})" if what else ""))
                    return
            offset += len(rows)
        if not self.project.image_scores(kind, name, limit=1):
            self.notify("No ranking yet", f"Press “Rank images” in Pre-annotate: model {name} has not ranked this project.")
        elif kind == "qc" and not self.project.image_scores(kind, name, limit=1, above=above):
            self.notify("Nothing to check", f"Model {name} agrees with every ranked label.")
        else:
            seen.clear()
            self.notify("End of the ranking", "Every ranked image has been shown; the walk starts again.")

    def jump(self, text: str) -> None:
        text = (text or "").strip()
        if not text or self._hold_leaving():
            return
        self.show(goto.resolve_jump(self.project, text, self.filter, self.annotator, walk=self.listing()))

    def listing(self) -> Any:
        """The list Prev/Next walk now (app.image_list): the filter's, or the QC ranking."""
        return image_list(self)

    def set_filter(self, name: str) -> None:
        if name == QC_FILTER:  # the Q walk as a list: checking others' labels is review work
            self.require_role("reviewer", "the label-QC filter")
        self.filter = name
        current = self.image
        walk = self.listing()
        self.count = walk.count()
        here = walk.index_of(current.id) if current is not None else None
        if here is not None:
            self.index = here
            self.emit("on_image")
            return
        self.show(walk.neighbour(None, 1))
        self._say_if_unranked()

    def qc_note(self) -> str | None:
        """Why the QC filter is empty, when it is and there is a reason to give (else None)."""
        if self.filter != QC_FILTER or self.count:
            return None
        walk = self.listing()
        name = self.app.model.name
        if getattr(walk, "hidden", False):
            return "Label QC is hidden during your blind second pass: submit it (or leave blind mode) first."
        if not walk.ranked():
            return (f"No ranking yet: model {name} has not ranked this project. Press “Rank images” in "
                    "Pre-annotate, then this filter lists the labels it disagrees with, most first.")
        return f"Model {name} agrees with every ranked label: nothing to check (rank again after new labels)."

    def _say_if_unranked(self) -> bool:
        note = self.qc_note()
        if note is not None:
            self.notify("Label QC: nothing to walk", note, seconds=8.0)
        return note is not None

    # -- the view ---------------------------------------------------------------------------
    def camera(self) -> CameraState:
        return CameraState.of(self.client.camera)

    def _fit_view(self, w: int, h: int, force: bool = False) -> None:
        """Fit a new image size; an image of the size already shown keeps the user's view."""
        if not force and self._view_size == (w, h):
            return
        self._view_size = (w, h)
        self.reset_view(w, h)

    def reset_view(self, w: int | None = None, h: int | None = None, scale: float | None = None) -> None:
        if w is None or h is None:
            if self.image is None:
                return
            w, h = self.image.width, self.image.height
        framing.fit_image(self.client.camera, self.canvas, w, h, VIEW_FOV, PANEL_PX, scale)

    def set_view_adjust(self, adjust: ViewAdjust) -> None:
        """Show the current photo with new brightness/contrast/gamma (the file is untouched)."""
        self.view_adjust = adjust
        if self.image is None or self.image_error:
            return
        rgb = self.app.images.get(self.image.abs_path)
        self.overlay.show_image(adjust.apply(rgb), self.image.width, self.image.height)

    def frame_selected(self) -> None:
        """Zoom onto the selected fruit (or proposal) so its keypoints can be placed."""
        if self.selected is not None and self.selected < len(self.fruits):
            b = self.fruits[self.selected].box
        elif self.selected_proposal is not None and self.selected_proposal < len(self.proposals):
            b = self.proposals[self.selected_proposal].box
        else:
            self.notify("No fruit selected", "Click a fruit (or press Tab) first, then C frames it.")
            return
        self.frame_box((b.x1, b.y1, b.x2, b.y2))

    def frame_box(self, box: tuple[float, float, float, float]) -> None:
        framing.frame_box(self.client.camera, self.canvas, box, VIEW_FOV, PANEL_PX)
        self.refresh_fruits(redraw_panels=False)  # handles keep their size on screen

    def screen_scale(self) -> float:
        """Screen px per image px at the canvas's full resolution. The camera reports the
        canvas's *rendered* size, which viser's adaptive resolution lowers while the browser
        is busy (787 px for a 900-px canvas): markers sized from that would be drawn larger
        than meant, by as much as the resolution happened to be lowered at draw time."""
        try:
            cam = self.camera()
            full_w, full_h = framing.canvas_size(self.client.camera, self.canvas)
            return screen_scale(replace(cam, width=full_w, height=full_h))
        except (AssertionError, ValueError):
            return 1.0

    # -- fruits -----------------------------------------------------------------------------
    def _load_head(self) -> None:
        if self.image is None or not self.annotator:
            self.fruits, self.head_id = [], None
            return
        snap = self._snapshot
        rev = snap.head(self.annotator) if snap is not None else self.project.head(self.image.id, self.annotator)
        self.fruits = list(rev.fruits) if rev is not None else []
        self.head_id = rev.id if rev is not None else None
        if self.selected is not None and self.selected >= len(self.fruits):
            self.selected = None

    def _load_proposals(self) -> None:
        self.proposals = []
        if self.image is None:
            return
        snap = self._snapshot
        props = snap.proposals if snap is not None else self.project.proposals(self.image.id)
        if props:  # the newest set, whichever model made it
            self.proposals = list(max(props, key=lambda p: p.id).fruits)

    def image_snapshot(self) -> ImageSnapshot:
        """The shown image's heads, proposals and notes: read once per image switch and shared
        by every panel drawing it (one round trip on PostgreSQL), read afresh at any other time
        (after an edit, a note, a review step)."""
        snap = self._snapshot
        if snap is not None and snap.image_id == self.image.id:
            return snap
        return self.project.image_snapshot(self.image.id)

    def settings(self) -> Any:
        return self.app.settings()

    def compute_pose(self, fruits: Sequence[Fruit]) -> PoseResult | None:
        if not fruits:
            return None
        st = self.settings()
        return pose_of_fruits(list(fruits), m=st.m, pixel_sigma=st.pixel_sigma)

    def draw_options(self) -> DrawOptions:
        return DrawOptions(selected=self.selected, pose_all=self.pose_all, visible=self.overlays_visible,
                           screen_scale=self.screen_scale(), m=self.settings().m)

    def refresh_fruits(self, redraw_panels: bool = True) -> None:
        self.pose = self.compute_pose(self.fruits)
        self.overlay.draw(self.fruits, self.pose, self.draw_options(), self.proposals, self.threshold,
                          self.selected_proposal)
        if redraw_panels:
            self.emit("on_fruits")

    def select(self, i: int | None) -> None:
        self.selected = i if i is not None and 0 <= i < len(self.fruits) else None
        self.refresh_fruits()

    def commit(self, fruits: Sequence[Fruit], provenance: str = "manual", select: int | None | str = "keep") -> bool:
        """Save the image's new fruit list as this annotator's next revision (autosave)."""
        if not self.require_annotator() or self.image is None:
            return False
        t0 = time.perf_counter()
        try:
            rev = self.project.save(self.image.id, self.annotator, list(fruits),
                                    base_revision_id=self.head_id, provenance=provenance)
        except ConflictError:
            save_log.debug("conflict image=%d annotator=%s base=%s ms=%.3f", self.image.id, self.annotator,
                           self.head_id, 1000 * (time.perf_counter() - t0))
            self._load_head()
            self.refresh_fruits()
            self.notify("Reloaded", "This image was changed in another window under your name; "
                        "its latest version is shown now. Please redo your last edit.", error=True)
            return False
        save_log.debug("saved image=%d annotator=%s revision=%s ms=%.3f", self.image.id, self.annotator,
                       rev.id if rev is not None else None, 1000 * (time.perf_counter() - t0))
        self.head_id = rev.id if rev is not None else self.head_id
        self.fruits = list(rev.fruits) if rev is not None else list(fruits)
        if select != "keep":
            self.selected = select if isinstance(select, int) else None
        if self.selected is not None and self.selected >= len(self.fruits):
            self.selected = None
        self.timings.setdefault("save", []).append(time.perf_counter() - t0)
        self.refresh_fruits()
        self.image = self.project.image(self.image.id)  # its state may have moved on
        self.emit("on_progress")
        return True

    def edit(self, fn: Callable[[list[Fruit]], list[Fruit]], select: int | None | str = "keep") -> bool:
        return self.commit(fn(list(self.fruits)), select=select)

    def edit_selected(self, fn: Callable[[list[Fruit], int], list[Fruit]]) -> bool:
        if self.selected is None:
            self.notify("No fruit selected", "Click a fruit (or press Tab) first.")
            return False
        return self.commit(fn(list(self.fruits), self.selected))

    def undo(self) -> None:
        if not self.require_annotator() or self.image is None:
            return
        if not self.project.can_undo(self.image.id, self.annotator):
            self.notify("Nothing to undo", "This image has no earlier revision of yours.")
            return
        try:
            rev = self.project.undo(self.image.id, self.annotator, base_revision_id=self.head_id)
        except ConflictError:
            self._load_head()
            self.refresh_fruits()
            self.notify("Reloaded", "Changed in another window; showing the latest version.", error=True)
            return
        self._after_history(rev)

    def redo(self) -> None:
        if not self.require_annotator() or self.image is None:
            return
        if not self.project.can_redo(self.image.id, self.annotator):
            self.notify("Nothing to redo", "No undone revision to restore.")
            return
        try:
            rev = self.project.redo(self.image.id, self.annotator, base_revision_id=self.head_id)
        except ConflictError:
            self._load_head()
            self.refresh_fruits()
            return
        self._after_history(rev)

    def _after_history(self, rev: Any) -> None:
        self.fruits = list(rev.fruits) if rev is not None else []
        self.head_id = rev.id if rev is not None else None
        if self.selected is not None and self.selected >= len(self.fruits):
            self.selected = None
        self.refresh_fruits()
        self.image = self.project.image(self.image.id)
        self.emit("on_progress")

    def copy_previous(self) -> None:
        if not self.require_annotator() or self.image is None:
            return
        prev = self.project.neighbour(self.image.id, -1, "all", self.annotator)
        rev = None
        while prev is not None and rev is None:
            rev = self.project.head(prev.id, self.annotator)
            if rev is None or not rev.fruits:
                rev = None
                prev = self.project.neighbour(prev.id, -1, "all", self.annotator)
        if rev is None:
            self.notify("Nothing to copy", "No earlier image has fruits of yours.")
            return
        copied = edits.copy_from(rev.fruits, self.annotator, self.image.width, self.image.height)
        if self.commit([*self.fruits, *copied]):
            self.notify("Copied", f"{len(copied)} fruits from {prev.name}.")

    # -- proposals (pre-annotation) ------------------------------------------------------------
    def visible_proposals(self) -> list[int]:
        return [j for j, p in enumerate(self.proposals) if edits.confidence(p) >= self.threshold]

    def accept_proposals(self, indices: Sequence[int]) -> bool:
        """Proposals ``indices`` made this annotator's fruits; False when nothing was saved."""
        if not self.require_annotator() or self.image is None or not indices:
            return False
        take = [edits.adopt(self.proposals[j], self.annotator) for j in indices if 0 <= j < len(self.proposals)]
        rest = [p for j, p in enumerate(self.proposals) if j not in set(indices)]
        if not self.commit([*self.fruits, *take], provenance="model"):
            return False
        self.set_proposals(rest)
        return True

    def set_proposals(self, fruits: Sequence[Fruit], model_name: str | None = None) -> None:
        """Replace this image's pending proposals (in the store, so every client sees the same)."""
        if self.image is None:
            return
        props = self.project.proposals(self.image.id)
        name = model_name or (max(props, key=lambda p: p.id).model_name if props else self.app.model.name)
        self.project.put_proposals(self.image.id, name, list(fruits))
        self.proposals = list(fruits)
        self.selected_proposal = None
        self.refresh_fruits()

    # -- plumbing ---------------------------------------------------------------------------
    def emit(self, hook: str) -> None:
        for p in self.panels:
            try:
                getattr(p, hook)()
            except Exception:  # noqa: BLE001 - one broken panel must not stop the others
                log.exception("panel %s.%s failed", type(p).__name__, hook)

    def notify(self, title: str, body: str, error: bool = False, seconds: float = 4.0) -> None:
        if self.closed:
            return
        try:
            self.client.add_notification(title, body, auto_close_seconds=seconds if not error else 8.0,
                                         color="red" if error else None)
        except Exception:  # noqa: BLE001
            log.debug("notification to a gone client dropped")


def _short(exc: BaseException) -> str:
    if isinstance(exc, ValidationError):
        errs = exc.errors()
        return "; ".join(str(e.get("msg", e)) for e in errs[:3])
    return str(exc)[:300]
