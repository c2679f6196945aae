"""The ``dfpe`` command.

Each sub-command lives in its own module under ``dfpe.commands`` with a ``register(app)``
function; heavy imports (torch, cv2, viser) stay inside the command bodies so that quick
commands (``dfpe status``) start fast. Commands from outside the library (the viser app)
plug in through the ``dfpe.commands`` entry-point group, so that dfpe/ never imports app/.
"""

from __future__ import annotations

import importlib
import logging
from importlib.metadata import entry_points

import typer

app = typer.Typer(
    name="dfpe",
    help="DFPE Studio: dragon-fruit pose annotation, review, export and pre-annotation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
) -> None:
    """DFPE Studio: dragon-fruit pose annotation, review, export and pre-annotation."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


#: Library command modules, in the order their commands are listed in --help.
COMMAND_MODULES: list[str] = [
    "dfpe.commands.pose",
    "dfpe.commands.convert",
    "dfpe.commands.project",
    "dfpe.commands.synth",
    "dfpe.commands.validate_pose",
    "dfpe.commands.review",
    "dfpe.commands.model",
    "dfpe.commands.models",
    "dfpe.commands.users",
    "dfpe.commands.store",
]


def _register_all() -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(app)
    for ep in entry_points(group="dfpe.commands"):
        try:
            ep.load()(app)
        except ImportError as exc:  # the app's extra dependencies may be missing
            logging.getLogger("dfpe").debug("command plugin %s not loaded: %s", ep.name, exc)


_register_all()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
