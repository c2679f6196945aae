"""Pre-annotation: run the model here or on every unlabelled image; accept or reject proposals.

Proposals live in the store (``put_proposals``), apart from anyone's annotation, drawn in
their own colour with their confidence. Accepting one copies it into the annotator's
revision with provenance ``model``; the batch run over unlabelled images is cancellable.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from app.model_runner import ModelUnavailable
from app.panels.base import Panel, set_options

log = logging.getLogger("dfpe.app")


def progress_text(done: int, total: int, elapsed_s: float) -> str:
    """``12 / 40 images · 1.9 s each · about 53 s left`` (no estimate before the first image)."""
    head = f"{done} / {total} images"
    if done <= 0 or elapsed_s <= 0:
        return head + " · estimating time left …"
    each = elapsed_s / done
    left = max(total - done, 0) * each
    return f"{head} · {each:.1f} s each · about {_duration(left)} left"


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class PreannotatePanel(Panel):
    title = "Pre-annotate"
    order = 50
    expand = False

    def build(self) -> None:
        s = self.s
        self.notice = self.gui.add_markdown(self._notice_text())
        runner = s.app.model
        self.picker = self.gui.add_dropdown("Model", tuple(runner.choices()), initial_value=runner.model,
                                            hint="The pre-annotation model for everybody on this project.")
        self.picker.on_update(s.handler(self._pick_model))
        self.verify = self.gui.add_checkbox("Fruit verifier", initial_value=runner.verify,
                                            hint="Each proposal judged by the model's fruit verifier (where it has one): fewer boxes on "
                                                 "things that are not fruit, but blurred or washed-out fruit turned down. For everybody.")
        self.verify.on_update(s.handler(self._toggle_verify))
        self.button("Run model on this image", self._run_here)
        self.button("Run on all unlabelled", self._start_batch)
        self.button("Rank images (uncertainty, label QC)", self._start_rank,
                    hint="The model's doubt orders the unlabelled images (M); its disagreement with saved labels the labelled ones (Q).")
        with self.gui.add_folder("Walk the ranking", expand_by_default=True):
            self.group("", {"Most doubtful (M)": "next_uncertain", "Check labels (Q)": "next_qc"})
        self.cancel = self.button("Cancel run", self._cancel, visible=False, color="red")
        self.bar = self.gui.add_progress_bar(0.0, visible=False, animated=True)
        self.run_status = self.gui.add_markdown("")
        self.threshold = self.gui.add_slider("Confidence ≥", min=0.0, max=1.0, step=0.05, initial_value=s.threshold)
        self.threshold.on_update(s.handler(self._threshold))
        self.pick = self.gui.add_dropdown("Proposal", ("none",), initial_value="none")
        self.pick.on_update(s.handler(self._pick))
        self.button("Accept proposal (Enter)", lambda: s.run_action("accept"))
        self.button("Accept all ≥ threshold (K)", lambda: s.run_action("accept_all"))
        self.button("Reject proposals (X)", lambda: s.run_action("reject_all"))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: The last ranking pass's counts (or its error), for whoever asks.
        self.last_rank: dict | None = None

    def _notice_text(self) -> str:
        err = self.s.app.model.status()
        return f"⚠ {err}. Pre-annotation is off; everything else works." if err else f"Model: `{self.s.app.model.describe()}`."

    def _pick_model(self, _e: object) -> None:
        s, runner = self.s, self.s.app.model
        ref = str(self.picker.value)
        if ref == runner.model:
            return
        if not s.may("admin"):  # the model is everybody's: put the picker back, then say why
            self.picker.value = runner.model
            s.require_role("admin", "changing the pre-annotation model")
        s.notify("Loading model", f"Loading {ref} …", seconds=2.0)
        try:
            desc = runner.use(ref)
        except ModelUnavailable as exc:
            self.picker.value = runner.model
            s.notify("Model not changed", f"{exc}. Still using {runner.describe()}.", error=True, seconds=8.0)
            return
        s.notify("Model", f"Pre-annotation now uses {desc}.")
        s.app.broadcast("on_model")

    def _toggle_verify(self, _e: object) -> None:
        s, runner = self.s, self.s.app.model
        on = bool(self.verify.value)
        if on == runner.verify:
            return
        if not s.may("admin"):  # everybody's model, as for the picker
            self.verify.value = runner.verify
            s.require_role("admin", "turning the fruit verifier on or off")
        try:
            desc = runner.set_verify(on)
        except ModelUnavailable as exc:
            self.verify.value = runner.verify
            s.notify("Verifier not changed", str(exc), error=True, seconds=8.0)
            return
        s.notify("Model", f"Pre-annotation now uses {desc}" + ("" if on else " (no fruit verifier)") + ".")
        s.app.broadcast("on_model")

    def on_model(self) -> None:
        runner = self.s.app.model
        set_options(self.picker, runner.choices())
        self.picker.value = runner.model
        self.verify.value = runner.verify
        self.notice.content = self._notice_text()

    def _threshold(self, _e: object) -> None:
        self.s.threshold = float(self.threshold.value)
        self.s.refresh_fruits()

    def _pick(self, _e: object) -> None:
        v = self.pick.value
        self.s.selected_proposal = None if v == "none" else int(v.split()[0].lstrip("#")) - 1
        self.s.refresh_fruits()

    def _loading(self) -> None:
        """Load the model before a run, saying so (the first load takes seconds)."""
        runner = self.s.app.model
        if runner.loaded:
            return
        self.run_status.content = f"Loading model `{runner.model}` …"
        note = self.s.client.add_notification("Loading model", f"{runner.model} …", loading=True,
                                              with_close_button=False)
        try:
            desc = runner.ensure_loaded()
            note.title, note.body = "Model loaded", desc
            self.s.app.broadcast("on_model")  # every tab's notice said "loaded on first use"
        except ModelUnavailable:
            note.title, note.body, note.color = "No model", runner.status() or "", "red"
            raise
        finally:
            note.loading, note.with_close_button, note.auto_close_seconds = False, True, 4.0
            self.run_status.content = ""

    def _run_here(self) -> None:
        s = self.s
        if s.image is None:
            return
        from dfpe.imageio import read_image

        try:
            self._loading()
            fruits = s.app.model.predict(read_image(s.image.abs_path))
        except ModelUnavailable as exc:
            self.notice.content = self._notice_text()
            s.notify("No model", str(exc), error=True)
            return
        s.set_proposals(fruits, s.app.model.name)
        shown = len(s.visible_proposals())
        s.notify("Proposals", f"{len(fruits)} proposals, {shown} at or above {s.threshold:.2f}.")

    def _start_run(self, target: Callable[[], None], name: str) -> None:
        """One background model run at a time (pre-annotation or ranking), with bar and cancel."""
        if self._thread is not None and self._thread.is_alive():
            self.s.notify("Already running", "A model run is in progress; cancel it first.")
            return
        self._stop.clear()
        self.cancel.visible = True
        self.bar.visible = True
        self.bar.value = 0.0
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._thread = thread  # published once started: a created, unstarted thread reads as finished

    def _start_batch(self) -> None:
        self._start_run(self._batch, "dfpe-preannotate")

    def _cancel(self) -> None:
        self._stop.set()

    def _start_rank(self) -> None:
        self.s.require_role("reviewer", "ranking the project's images")
        self._start_run(self._rank, "dfpe-rank")

    def _rank(self) -> None:
        """Off the worker: one model pass over every image, scores stored for the walks."""
        s = self.s
        from app.model_runner import ModelUnavailable

        self.last_rank = None
        t0 = time.monotonic()

        def progress(done: int, total: int) -> None:  # the bar, and the count with its ETA
            self.bar.value = round(100.0 * done / max(total, 1), 1)
            self.run_status.content = progress_text(done, total, time.monotonic() - t0)

        try:
            self._loading()
            t0 = time.monotonic()
            counts = s.app.model.rank(s.project, on_progress=progress, stop=lambda: self._stop.is_set() or s.closed)
            self.last_rank = {"model": s.app.model.name, **counts}
            s.notify("Ranking " + ("cancelled" if self._stop.is_set() else "finished"),
                     f"{counts['uncertainty']} unlabelled images by doubt (M), {counts['qc']} labelled by disagreement (Q)"
                     + (f", {counts['failed']} unreadable" if counts["failed"] else "") + ".", seconds=8.0)
            s.ranked_seen.clear()
        except ModelUnavailable as exc:
            self.last_rank = {"error": str(exc)}
            s.notify("No model", str(exc), error=True)
        except Exception as exc:  # noqa: BLE001
            self.last_rank = {"error": repr(exc)}
            log.exception("ranking failed")
            s.notify("Ranking failed", "See the server log.", error=True)
        finally:
            if not s.closed:
                self.cancel.visible = False
                self.bar.visible = False
                self.run_status.content = ""

    def _batch(self) -> None:
        """Off the worker (it takes minutes): reads only, writes proposals, checks cancel each image."""
        s = self.s
        from dfpe.errors import ImageError
        from dfpe.imageio import read_image

        done = failed = 0
        try:
            self._loading()
            total = s.project.image_count("unlabelled")
            after = None
            t0 = time.monotonic()
            self.run_status.content = progress_text(0, total, 0.0)
            while not self._stop.is_set() and not s.closed:
                row = s.project.neighbour(after, 1, "unlabelled")
                if row is None:
                    break
                after = row.id
                try:
                    fruits = s.app.model.predict(read_image(row.abs_path))
                    s.project.put_proposals(row.id, s.app.model.name, fruits)
                except ImageError as exc:
                    failed += 1
                    log.warning("pre-annotate: %s", exc)
                except ModelUnavailable:
                    raise
                except Exception:  # noqa: BLE001 - one image's failure must not end the run
                    failed += 1
                    log.exception("pre-annotate: %s failed", row.path)
                done += 1
                self.bar.value = round(100.0 * done / max(total, 1), 1)
                self.run_status.content = progress_text(done, total, time.monotonic() - t0)
            stopped = self._stop.is_set()
            self.run_status.content = (f"{'Cancelled' if stopped else 'Done'}: {done} / {total} images in "
                                       f"{_duration(time.monotonic() - t0)}")
            s.notify("Pre-annotation " + ("cancelled" if stopped else "finished"),
                     f"{done - failed} images got proposals" + (f", {failed} failed (see the server log)" if failed else "") + ".")
        except ModelUnavailable as exc:
            s.notify("No model", str(exc), error=True)
        except Exception:  # noqa: BLE001
            log.exception("pre-annotation run failed")
            s.notify("Pre-annotation failed", "See the server log.", error=True)
        finally:
            if not s.closed:
                self.cancel.visible = False
                self.bar.visible = False
                self.notice.content = self._notice_text()
                s.run(lambda: (s._load_proposals(), s.refresh_fruits()))

    def on_fruits(self) -> None:
        s = self.s
        opts = ["none"] + [f"#{j + 1} {s.proposals[j].confidence or 0:.2f} {s.proposals[j].orientation.value}"
                           for j in s.visible_proposals()]
        set_options(self.pick, opts)
        sel = s.selected_proposal
        match = [o for o in opts[1:] if sel is not None and o.startswith(f"#{sel + 1} ")]
        self.pick.value = match[0] if match else "none"

    on_image = on_fruits

    def on_close(self) -> None:
        self._stop.set()


PANEL = PreannotatePanel
