"""The ``dfpe`` command.

Each sub-command lives in its own module under ``dfpe.commands`` with a ``register(app)``
function; heavy imports (torch, cv2, viser) stay inside the command bodies so that quick
commands (``dfpe status``) start fast. Commands from outside the library (the viser app)
plug in through the ``dfpe.commands`` entry-point group, so that dfpe/ never imports app/.

``dfpe CMD …`` for a library command loads only CMD's module: the other modules and the
entry-point scan are a tenth of a second that ``dfpe convert`` on a folder would otherwise
spend before its first file. ``dfpe --help``, a plugin's command, or ``from dfpe.cli import
app`` get every command.
"""

from __future__ import annotations

import importlib
import logging
import sys
from typing import Any

import typer


def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
) -> None:
    """DFPE Studio: dragon-fruit pose annotation, review, export and pre-annotation."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


#: Library command modules, in the order their commands are listed in --help, with the
#: commands each registers (tests/test_cli_start.py pins these to what ``register`` adds).
COMMANDS: dict[str, tuple[str, ...]] = {
    "dfpe.commands.pose": ("pose",),
    "dfpe.commands.convert": ("convert",),
    "dfpe.commands.project": ("init", "add-images", "status", "import", "export"),
    "dfpe.commands.synth": ("synth", "synth-sample"),
    "dfpe.commands.validate_pose": ("validate-pose",),
    "dfpe.commands.review": ("review-settings", "review-compare", "disputes", "resolve", "review-report"),
    "dfpe.commands.model": ("model-info", "train", "train-refiner", "train-verifier", "predict", "eval"),
    "dfpe.commands.models": ("models", "rank"),
    "dfpe.commands.users": ("users",),
    "dfpe.commands.store": ("migrate-store",),
}
COMMAND_MODULES: list[str] = list(COMMANDS)
_MODULE_OF = {cmd: module for module, cmds in COMMANDS.items() for cmd in cmds}


def build_app(command: str | None = None) -> typer.Typer:
    """The ``dfpe`` app with every command, or with only the library module that holds
    ``command`` when it names one."""
    app = typer.Typer(
        name="dfpe",
        help="DFPE Studio: dragon-fruit pose annotation, review, export and pre-annotation.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    app.callback()(_root)
    module = _MODULE_OF.get(command or "")
    if module is not None:
        importlib.import_module(module).register(app)
        return app
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(app)
    from importlib.metadata import entry_points  # a fifth of a library command's start-up

    for ep in entry_points(group="dfpe.commands"):
        try:
            ep.load()(app)
        except ImportError as exc:  # the app's extra dependencies may be missing
            logging.getLogger("dfpe").debug("command plugin %s not loaded: %s", ep.name, exc)
    return app


def command_of(args: list[str]) -> str | None:
    """The sub-command ``args`` name: the first word that is no option (the root's options,
    ``-v`` and ``--help``, take no value)."""
    return next((a for a in args if not a.startswith("-")), None)


def __getattr__(name: str) -> Any:
    if name == "app":  # every command, built on first use
        app = globals()["app"] = build_app()
        return app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def main() -> None:
    build_app(command_of(sys.argv[1:]))()


if __name__ == "__main__":
    main()
