"""Who is annotating in this browser: the person the gate let in, never a typed name."""

from __future__ import annotations

import html

from app.panels.base import Panel


class IdentityPanel(Panel):
    title = "Annotator"
    order = 10

    def build(self) -> None:
        self.status = self.gui.add_markdown("")
        self.on_identity()

    def on_identity(self) -> None:
        ident = self.s.identity
        if ident is None:
            self.status.content = "_Not signed in._"
            return
        how = "with this server's access token" if ident.mode == "token" else "with your account"
        self.status.content = (f"Signed in as **{html.escape(ident.user)}** ({ident.role}), {how}; "
                               "your edits are saved under this name.  \n[Log out](/__dfpe/logout)")


PANEL = IdentityPanel
