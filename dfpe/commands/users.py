"""``dfpe users add|remove|list|passwd``: the accounts ``dfpe annotate`` logs people in with.

Passwords are read from the terminal (twice), or from standard input with
``--password-stdin`` (scripts); never from the command line, where ``ps`` would show them.
"""

from __future__ import annotations

import getpass
import sys
from typing import Annotated

import typer

from dfpe.commands.common import ProjectArg, fail, open_project

users = typer.Typer(help="Accounts for 'dfpe annotate': annotators, reviewers, admins.", no_args_is_help=True)

NameArg = Annotated[str, typer.Argument(help="User name (letters, digits, _.@-).")]
RoleOpt = Annotated[str, typer.Option("--role", help="annotator | reviewer | admin.")]
StdinOpt = Annotated[bool, typer.Option("--password-stdin", help="Read the password from standard input (one line).")]


def _password(stdin: bool) -> str:
    if stdin:
        return sys.stdin.readline().rstrip("\r\n")
    first = getpass.getpass("Password: ")
    if getpass.getpass("Again: ") != first:
        print("error: the two passwords differ", file=sys.stderr)
        raise typer.Exit(code=1)
    return first


@users.command("add")
def add(project: ProjectArg, name: NameArg, role: RoleOpt = "annotator", password_stdin: StdinOpt = False) -> None:
    """Add a user with a role and a password (argon2id hash in the project database)."""
    from dfpe.errors import DfpeError

    p = open_project(project)
    try:
        u = p.add_user(name, role, _password(password_stdin), actor=_os_user())
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(f"{project}: user {u.name} added ({u.role})")


@users.command("remove")
def remove(project: ProjectArg, name: NameArg) -> None:
    """Remove a user; their sessions end at once (their annotations stay)."""
    from dfpe.errors import DfpeError

    p = open_project(project)
    try:
        p.remove_user(name, actor=_os_user())
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(f"{project}: user {name} removed")


@users.command("passwd")
def passwd(project: ProjectArg, name: NameArg,
           role: Annotated[str, typer.Option("--role", help="Also change the role.")] = None,  # type: ignore[assignment]
           password_stdin: StdinOpt = False) -> None:
    """Set a new password (and optionally role); the user's open sessions end."""
    from dfpe.errors import DfpeError

    p = open_project(project)
    try:
        u = p.set_password(name, _password(password_stdin), role=role, actor=_os_user())
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(f"{project}: password of {u.name} changed ({u.role})")


@users.command("list")
def list_(project: ProjectArg) -> None:
    """The users, their roles and when their password was last set."""
    from datetime import datetime, timezone

    p = open_project(project)
    try:
        rows = p.users()
    finally:
        p.close()
    if not rows:
        print(f"{project}: no users (dfpe annotate serves loopback only, with a token)")
        return
    for u in rows:
        changed = datetime.fromtimestamp(u.pw_changed_at, timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        print(f"{u.name}\t{u.role}\tpassword set {changed}")


def _os_user() -> str | None:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001
        return None


def register(app: typer.Typer) -> None:
    app.add_typer(users, name="users")
