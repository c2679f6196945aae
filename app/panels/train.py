"""Train on this project: fine-tune the current model on the project's labels in a background
process, watch it, cancel it, read the held-out figures before and after, use the result."""

from __future__ import annotations

import time

from app.model_runner import ModelUnavailable
from app.panels.base import Panel, set_options

FIGURES = (("box_recall", "box recall"), ("kp_mAP50_tight", "keypoint mAP50 (tight)"),
           ("orientation_accuracy", "front/back right"), ("roll_median_deg", "roll median °"),
           ("yaw_median_deg", "yaw median °"), ("yaw_p95_deg", "yaw p95 °"))


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}"


class TrainPanel(Panel):
    title = "Train"
    order = 55
    expand = False

    def build(self) -> None:
        s = self.s
        self.gui.add_markdown("Fine-tune on this project's labels (consensus, else the latest). "
                              "Some images are held out by hash to measure the result.")
        self.name = self.gui.add_text("New model name", initial_value=time.strftime("mine-%Y%m%d-%H%M"))
        self.init = self.gui.add_dropdown("Start from", tuple(self._inits()), initial_value=self._default_init())
        self.minutes = self.gui.add_slider("Time budget (min)", min=1, max=60, step=1, initial_value=10)
        self.go = self.button("Train on this project", self._start)
        self.cancel = self.button("Cancel training", self._cancel, visible=False, color="red")
        self.bar = self.gui.add_progress_bar(0.0, visible=False, animated=True)
        self.status = self.gui.add_markdown("")
        self.result = self.gui.add_markdown("")
        self.plot = None
        self.use = self.button("Use this model for pre-annotation", self._use, visible=False)
        self._shown_summary: object = None
        self.on_training()

    def _inits(self) -> list[str]:
        runner = self.s.app.model
        from dfpe.model.io import BUILTIN_ALIASES, BUILTIN_WEIGHTS

        out = [n for n, path in BUILTIN_WEIGHTS.items() if n not in BUILTIN_ALIASES and path.exists()] or ["default"]
        try:
            out += [m.name for m in self.s.project.models() if m.kind == "dfpe"]
        except Exception:  # noqa: BLE001
            pass
        if runner.model not in out and runner.model.endswith(".pt"):
            out.append(runner.model)
        return out

    def _default_init(self) -> str:
        cur = self.s.app.model.model
        return cur if cur in self._inits() else "default"

    def _start(self) -> None:
        s, job = self.s, self.s.app.training
        s.require_role("admin", "training a model")
        name = (self.name.value or "").strip()
        if not name:
            s.notify("Name needed", "Give the new model a name.", error=True)
            return
        if s.project.model(name) is not None:
            s.notify("Name taken", f"A model named {name!r} is already registered; choose another name.", error=True)
            return
        try:
            job.start(name, str(self.init.value), float(self.minutes.value), actor=s.annotator or None)
        except RuntimeError as exc:
            s.notify("Training", str(exc), error=True)

    def _cancel(self) -> None:
        self.s.require_role("admin", "cancelling a training run")
        if self.s.app.training.cancel():
            self.s.notify("Training", "Cancelling …")

    def _use(self) -> None:
        s, summary = self.s, self.s.app.training.state.summary
        s.require_role("admin", "changing the pre-annotation model")
        if not summary or "registered" not in summary:
            return
        try:
            desc = s.app.model.use(summary["registered"])
        except ModelUnavailable as exc:
            s.notify("Model not changed", str(exc), error=True, seconds=8.0)
            return
        s.notify("Model", f"Pre-annotation now uses {desc}.")
        s.app.broadcast("on_model")

    def on_model(self) -> None:
        set_options(self.init, self._inits())

    def on_training(self) -> None:
        st = self.s.app.training.state
        running = st.status == "running"
        self.go.disabled = running
        self.cancel.visible = running
        self.bar.visible = running
        last = st.last
        if running:
            self.bar.value = round(100.0 * float(last.get("fraction", 0.0)), 1)
            parts = [f"**Training `{st.name}`** from `{st.init}`, {st.minutes:g} min budget"]
            stage = last.get("stage")
            if stage == "evaluate":
                parts.append(f"measuring the held-out images ({last.get('what', '')})")
            elif stage:
                parts.append(stage + (f", epoch {last['epoch']}" if "epoch" in last else "")
                             + (f", loss {last['loss']:.3f}" if "loss" in last else ""))
            if "eta_s" in last:
                parts.append(f"elapsed {_clock(last['elapsed_s'])}, about {_clock(last['eta_s'])} left")
            self.status.content = " · ".join(parts)
        elif st.status == "failed":
            self.status.content = f"⚠ Training `{st.name}` failed: {st.error}"
        elif st.status == "cancelled":
            self.status.content = f"Training `{st.name}` was cancelled; nothing was registered."
        elif st.status == "finished":
            self.status.content = f"✓ Trained `{st.name}` in {_clock(last.get('elapsed_s', 0.0))}."
        if st.status == "finished" and st.summary is not None and st.summary is not self._shown_summary:
            self._show_summary(st.summary)
        self.use.visible = st.status == "finished"

    def _show_summary(self, summary: dict) -> None:
        self._shown_summary = summary
        b, a = summary["before"], summary["after"]
        rows = [f"| {label} | {b[k]:.3f} | {a[k]:.3f} |" for k, label in FIGURES if k in b]
        self.result.content = "\n".join([
            f"Held out: {summary['heldout_images']} images (never trained on); trained on {summary['train_images']}.", "",
            f"| held-out | before (`{summary['init']}`) | after |", "| --- | --- | --- |", *rows])
        plot = summary.get("plot")
        if plot:
            from dfpe.imageio import read_image

            try:
                rgb = read_image(plot)
            except Exception:  # noqa: BLE001 - the table already says it all
                return
            if self.plot is None:
                with self.folder:
                    self.plot = self.gui.add_image(rgb, label="held-out before / after", format="png")
            else:
                self.plot.image = rgb


PANEL = TrainPanel
