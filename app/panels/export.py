"""Export from the app through the store's exporters (YOLO pseudo four-keypoint, LabelMe, COCO).

Exports land inside the project's ``exports/`` folder, nowhere else: the folder field names a
sub-folder of it (``..``, absolute paths and symbolic links out are refused); admins only.
"""

from __future__ import annotations

import threading
from pathlib import Path

from dfpe.fsutil import inside

from app.panels.base import Panel

FORMATS = ("yolo", "labelme", "coco")
EXPORTS = "exports"


class ExportPanel(Panel):
    title = "Export"
    order = 60
    expand = False

    def build(self) -> None:
        self.fmt = self.gui.add_dropdown("Format", FORMATS, initial_value="yolo")
        self.which = self.gui.add_dropdown("Annotations", ("consensus", "latest", "mine"), initial_value="consensus",
                                           hint="consensus (else the newest head), the newest head, or only yours")
        self.out = self.gui.add_text("Into folder", initial_value="", hint="a sub-folder of the project's exports/ "
                                     "(empty: exports/ itself); the format's name is added")
        # The CLI's options (dfpe export --val-fraction / --single-class / --copy-images), YOLO only.
        self.val_fraction = self.gui.add_number("Val fraction", initial_value=0.2, min=0.0, max=1.0, step=0.05,
                                                hint="YOLO: the share of images (by split group) in the val split")
        self.single_class = self.gui.add_checkbox("Single class", initial_value=False,
                                                  hint="YOLO: one class, the orientation in the keypoint slots (as --single-class)")
        self.copy_images = self.gui.add_checkbox("Copy images", initial_value=False,
                                                 hint="YOLO: copy the image files (default: links to the project's)")
        self.fmt.on_update(self.s.handler(lambda _e: self._show_options()))
        self.go = self.button("Export", self._start)
        self.bar = self.gui.add_progress_bar(0.0, visible=False, animated=True)
        self.result = self.gui.add_markdown("")
        self._thread: threading.Thread | None = None

    def _show_options(self) -> None:
        yolo = self.fmt.value == "yolo"
        for el in (self.val_fraction, self.single_class, self.copy_images):
            el.visible = yolo

    def options(self) -> dict[str, object]:
        """The format's options as the store's exporter takes them (checked before anything is written)."""
        if self.fmt.value != "yolo":
            return {}
        frac = float(self.val_fraction.value)
        if not 0.0 <= frac <= 1.0:
            raise ValueError(f"val fraction = {frac} must be between 0 and 1")
        return {"val_fraction": frac, "single_class": bool(self.single_class.value),
                "images": "copy" if self.copy_images.value else "link"}

    def _target(self) -> Path:
        return inside(self.s.project.root / EXPORTS, f"{(self.out.value or '').strip() or '.'}/{self.fmt.value}")

    def _start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            self.s.notify("Export running", "Wait for the current export to finish.")
            return
        self.s.require_role("admin", "exporting")
        which = self.which.value
        if which == "mine":
            if not self.s.require_annotator():
                return
            which = self.s.annotator
        out = self._target()  # raises (a clear "Not done") before anything is written
        options = self.options()
        self.bar.value = 0.0
        self.bar.visible = True
        self.go.disabled = True
        actor = self.s.actor()
        self._thread = threading.Thread(target=self._run, args=(self.fmt.value, out, which, actor, options), daemon=True)
        self._thread.start()

    def _progress(self, done: int, total: int) -> None:
        self.bar.value = 100.0 * done / max(total, 1)

    def _run(self, fmt: str, out: Path, which: str, actor: object, options: dict[str, object]) -> None:
        from dfpe.store.base import acting_as

        s = self.s
        note = s.client.add_notification("Exporting", f"{fmt} → {out}", loading=True, with_close_button=False)
        try:
            with acting_as(actor):  # the audit row names who exported, from which session and address
                report = s.project.export(fmt, out, which=which, progress=False, on_progress=self._progress,
                                          **options)
            text = str(report)
            self.result.content = f"✓ {text}"
            note.title, note.body, note.loading, note.with_close_button = "Exported", f"{text}", False, True
            note.auto_close_seconds = 15.0
        except Exception as exc:  # noqa: BLE001 - shown to the user, logged by the store
            self.result.content = f"✗ export failed: {exc}"
            note.title, note.body, note.loading, note.with_close_button = "Export failed", str(exc), False, True
            note.color = "red"
        finally:
            self.bar.visible = False
            self.go.disabled = False


PANEL = ExportPanel
