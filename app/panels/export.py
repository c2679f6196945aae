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
        self.go = self.button("Export", self._start)
        self.bar = self.gui.add_progress_bar(0.0, visible=False, animated=True)
        self.result = self.gui.add_markdown("")
        self._thread: threading.Thread | None = None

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
        self.bar.value = 0.0
        self.bar.visible = True
        self.go.disabled = True
        actor = self.s.actor()
        self._thread = threading.Thread(target=self._run, args=(self.fmt.value, out, which, actor), daemon=True)
        self._thread.start()

    def _progress(self, done: int, total: int) -> None:
        self.bar.value = 100.0 * done / max(total, 1)

    def _run(self, fmt: str, out: Path, which: str, actor: object) -> None:
        from dfpe.store.base import acting_as

        s = self.s
        note = s.client.add_notification("Exporting", f"{fmt} → {out}", loading=True, with_close_button=False)
        try:
            with acting_as(actor):  # the audit row names who exported, from which session and address
                report = s.project.export(fmt, out, which=which, progress=False, on_progress=self._progress)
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
