"""What a panel is: a folder of GUI elements for one client, told when things change."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from app.session import Session


def set_options(dropdown: Any, options: Any) -> None:
    """A dropdown's options, sent only when they change: viser sends every assignment, and
    the browser re-renders the dropdown for it (three of them on every next image)."""
    options = tuple(options)
    if tuple(dropdown.options) != options:
        dropdown.options = options


class Panel:
    title: str = ""
    order: int = 100
    expand: bool = True

    def __init__(self, session: "Session") -> None:
        self.s = session
        self.gui = session.client.gui
        with self.gui.add_folder(self.title, order=self.order, expand_by_default=self.expand) as folder:
            self.folder = folder
            self.build()

    def build(self) -> None:
        """Add the elements (inside the panel's folder)."""

    def button(self, label: str, fn: Callable[[], Any], **kw: Any) -> Any:
        b = self.gui.add_button(label, **kw)
        b.on_click(self.s.handler(lambda _e: fn()))
        return b

    def group(self, label: str, actions: dict[str, str]) -> Any:
        """A row of buttons (``{button text: action name}``) running ``app.actions`` entries."""
        g = self.gui.add_button_group(label, tuple(actions))
        g.on_click(self.s.handler(lambda e: self.s.run_action(actions[g.value]), user_only=False))
        return g

    # Hooks, all run on the client's worker.
    def on_image(self) -> None: ...
    def on_fruits(self) -> None: ...
    def on_identity(self) -> None: ...
    def on_progress(self) -> None: ...
    def on_tool(self) -> None: ...
    def on_model(self) -> None: ...
    def on_training(self) -> None: ...
    def on_close(self) -> None: ...
    def on_review_mode(self) -> None:
        """The tab's review mode (``session.review_mode``) changed."""

    def on_review_request(self, mode: str, whose: str | None) -> None:
        """Another panel asks for review mode ``mode`` (``whose``: the annotator to cross-verify)."""

    def release_review_view(self) -> None:
        """Another panel took the review overlay (``session.claim_review_view``): stop drawing it."""
