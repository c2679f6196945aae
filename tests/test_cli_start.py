"""``dfpe CMD`` loads only CMD's module: the same commands, help and behaviour as the full
app, started faster."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import typer
from typer.testing import CliRunner

from dfpe import cli


def _names(app: typer.Typer) -> list[str]:
    return [c.name for c in app.registered_commands] + [g.name for g in app.registered_groups]  # type: ignore[misc]


def test_command_table_is_what_the_modules_register() -> None:
    for module, commands in cli.COMMANDS.items():
        app = typer.Typer()
        importlib.import_module(module).register(app)
        assert tuple(_names(app)) == commands, module


def test_the_full_app_has_every_command() -> None:
    names = _names(cli.app)
    library = {c for cmds in cli.COMMANDS.values() for c in cmds}
    assert set(names) - library == {"annotate"}  # the app's plugin, through the entry point
    assert len(names) == len(set(names))


def test_command_of_skips_the_root_options() -> None:
    assert cli.command_of(["-v", "convert", "a", "b"]) == "convert"
    assert cli.command_of(["--help"]) is None
    assert cli.command_of([]) is None


def test_lean_app_answers_as_the_full_one(tmp_path: Path) -> None:
    runner = CliRunner()
    for args in (["convert", "--help"], ["convert"], ["convert", str(tmp_path / "missing"), str(tmp_path / "o"),
                                                      "--to", "yolo"], ["status", "--help"]):
        lean = runner.invoke(cli.build_app(args[0]), args)
        full = runner.invoke(cli.app, args)
        assert (lean.exit_code, lean.output) == (full.exit_code, full.output), args


def test_convert_starts_without_the_other_commands() -> None:
    probe = ("import sys, runpy; sys.argv = ['dfpe', 'convert', '--help']\n"
             "try:\n    runpy.run_module('dfpe.cli', run_name='__main__')\nexcept SystemExit:\n    pass\n"
             "print(sorted(m for m in sys.modules if m.startswith(('dfpe.commands.', 'app'))))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(Path(__file__).parents[1]), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "['dfpe.commands.convert']"


def test_convert_parses_its_arguments_without_pydantic(tmp_path: Path) -> None:
    """typer 0.29 builds a pydantic TypeAdapter per parameter: a tenth of a second of every
    command's start-up (pyproject.toml keeps typer below it; this fails on one that does)."""
    probe = ("import sys, runpy; sys.argv = ['dfpe', 'convert', sys.argv[1], sys.argv[2], '--to', 'yolo']\n"
             "try:\n    runpy.run_module('dfpe.cli', run_name='__main__')\nexcept SystemExit as e:\n"
             "    print('exit', e.code)\n"
             "print(sorted(m for m in sys.modules if m == 'pydantic' or m.startswith('pydantic.')))")
    src = tmp_path / "labels"
    src.mkdir()
    done = subprocess.run([sys.executable, "-c", probe, str(src), str(tmp_path / "out")], capture_output=True,
                          text=True, timeout=120,
                          env={"PYTHONPATH": str(Path(__file__).parents[1]), "PATH": "/usr/bin:/bin"})
    lines = done.stdout.splitlines()
    assert lines[-2].startswith("exit") and "nothing to convert" in done.stderr.lower(), (done.stdout, done.stderr)
    assert lines[-1] == "[]", lines[-1]


def test_warning_kinds_group_as_the_patterns_say() -> None:
    """The memo on zeroed digits groups exactly as the two substitutions on every warning."""
    import random

    from dfpe.commands.convert import _NUMBER, _QUOTED, warning_kinds

    def reference(warnings: list[str]) -> list[tuple[int, str]]:
        kinds: dict[str, list] = {}
        for w in warnings:
            head, sep, rest = w.partition(": ")
            text = rest if sep and ("/" in head or "\\" in head or head.endswith(".json")) else w
            key = _QUOTED.sub("'…'", _NUMBER.sub("#", text))
            kinds.setdefault(key, [0, w])[0] += 1
        return [(n, e) for n, e in kinds.values()]

    rng = random.Random(0)
    alphabet = "0123456789-.,e+' ab/:\\٣\udcff"
    for _ in range(5000):
        s = "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 30)))
        batch = [s, s.translate(str.maketrans("0123456789", "9876543210")), s.replace("1", ""), f"x/{s}.json: {s}"]
        assert warning_kinds(batch) == reference(batch), s
