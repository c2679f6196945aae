"""The selected fruit's pose in numbers (the same dfpe.geometry result the overlay draws)."""

from __future__ import annotations

from app.labels import STATUS_TEXT, roll_text, yaw_text
from app.panels.base import Panel


class PosePanel(Panel):
    title = "Pose"
    order = 40

    def build(self) -> None:
        self.text = self.gui.add_markdown("_Select a fruit._")

    def on_fruits(self) -> None:
        s = self.s
        pose = s.pose
        if pose is None or not s.fruits:
            self.text.content = "_No fruits on this image._"
            return
        rows = range(len(s.fruits)) if s.pose_all or s.selected is None else [s.selected]
        lines = []
        for i in rows:
            status = pose.status_names[i]
            head = f"**#{i + 1}** "
            if status == "missing_keypoint":
                lines.append(head + STATUS_TEXT[status])
                continue
            nums = f"<span class='dfpe-pose' data-fruit='{i + 1}'>{roll_text(pose, i)} · {yaw_text(pose, i)}</span>"
            flag = "" if status == "ok" else f"  \n⚠ **{status}** — {STATUS_TEXT.get(status, status)}"
            lines.append(f"{head}{nums}  \nsilhouette yaw {pose.yaw_silhouette_deg[i]:.1f}° · n = {pose.n[i]:.3f}{flag}")
        self.text.content = "\n\n".join(lines) if lines else "_Select a fruit._"

    on_image = on_fruits


PANEL = PosePanel
