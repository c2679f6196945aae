"""Accounts for the annotation server: a name, a role, an argon2id password hash.

The roles are a ladder of what a person may do (see :func:`may`): annotators label;
reviewers also cross-verify and settle disputes (never their own); admins also change
settings, users and exports. A password change or a removal revokes the person's sessions
(``pw_changed_at``: the server refuses session cookies issued before it).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from typing import Literal

from dfpe.errors import DfpeError
from dfpe.store.base import StoreBase, audit, now

Role = Literal["annotator", "reviewer", "admin"]
ROLES: tuple[Role, ...] = ("annotator", "reviewer", "admin")
_RANK = {r: i for i, r in enumerate(ROLES)}
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$")
MIN_PASSWORD = 8


class UserError(DfpeError):
    """A bad user name, role or password, or a user that does not exist."""


@dataclass(frozen=True)
class UserRow:
    name: str
    role: Role
    created_at: str
    pw_changed_at: float


def may(role: str | None, needed: Role) -> bool:
    """Whether ``role`` includes what ``needed`` may do (admin ⊇ reviewer ⊇ annotator)."""
    return role in _RANK and _RANK[role] >= _RANK[needed]


def check_name(name: str) -> str:
    if not NAME_RE.match(name or "") or name.lower() == "consensus":
        raise UserError(f"{name!r}: a user name is 1–64 letters, digits or _.@- (starting with a letter "
                        "or digit), and not 'consensus'")
    return name


def check_role(role: str) -> Role:
    if role not in _RANK:
        raise UserError(f"{role!r}: the role is one of {', '.join(ROLES)}")
    return role  # type: ignore[return-value]


def _hasher():  # noqa: ANN202 - argon2 is imported only by the commands that need it
    from argon2 import PasswordHasher

    return PasswordHasher()  # argon2id, RFC 9106 low-memory profile


def hash_password(password: str) -> str:
    if len(password or "") < MIN_PASSWORD:
        raise UserError(f"a password has at least {MIN_PASSWORD} characters")
    return _hasher().hash(password)


class UsersMixin(StoreBase):
    def users(self) -> list[UserRow]:
        rows = self.db.conn.execute("SELECT name, role, created_at, pw_changed_at FROM users ORDER BY name").fetchall()
        return [UserRow(*r) for r in rows]

    def has_users(self) -> bool:
        return self.db.conn.execute("SELECT 1 FROM users LIMIT 1").fetchone() is not None

    def user(self, name: str) -> UserRow | None:
        r = self.db.conn.execute("SELECT name, role, created_at, pw_changed_at FROM users WHERE name = ?",
                                 (name,)).fetchone()
        return None if r is None else UserRow(*r)

    def reviewers(self) -> list[str]:
        """Users whose role lets them review (empty: the project has no accounts)."""
        return [u.name for u in self.users() if may(u.role, "reviewer")]

    def add_user(self, name: str, role: str, password: str, actor: str | None = None) -> UserRow:
        check_name(name)
        role = check_role(role)
        pw_hash = hash_password(password)
        with self.db.write() as conn:
            if conn.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone():
                raise UserError(f"{self.root}: user {name!r} exists (change it with 'dfpe users passwd')")
            conn.execute("INSERT INTO users (name, role, pw_hash, created_at, pw_changed_at) VALUES (?, ?, ?, ?, ?)",
                         (name, role, pw_hash, now(), time.time()))
            audit(conn, "user_add", actor=actor, detail={"user": name, "role": role})
        return self.user(name)  # type: ignore[return-value]

    def remove_user(self, name: str, actor: str | None = None) -> None:
        with self.db.write() as conn:
            if conn.execute("DELETE FROM users WHERE name = ?", (name,)).rowcount == 0:
                raise UserError(f"{self.root}: no user {name!r}")
            audit(conn, "user_remove", actor=actor, detail={"user": name})

    def set_password(self, name: str, password: str, role: str | None = None, actor: str | None = None) -> UserRow:
        """A new password (and optionally a new role); the user's open sessions end."""
        pw_hash = hash_password(password)
        with self.db.write() as conn:
            old = conn.execute("SELECT role FROM users WHERE name = ?", (name,)).fetchone()
            if old is None:
                raise UserError(f"{self.root}: no user {name!r}")
            new_role = check_role(role) if role is not None else old[0]
            # strictly later than any cookie issued this second
            conn.execute("UPDATE users SET pw_hash = ?, role = ?, pw_changed_at = ? WHERE name = ?",
                         (pw_hash, new_role, time.time(), name))
            audit(conn, "user_passwd", actor=actor, detail={"user": name, "role": new_role})
        return self.user(name)  # type: ignore[return-value]

    def verify_password(self, name: str, password: str) -> UserRow | None:
        """The user when ``password`` is theirs, else None (the same cost either way)."""
        from argon2.exceptions import InvalidHashError, VerificationError

        r = self.db.conn.execute("SELECT pw_hash FROM users WHERE name = ?", (name,)).fetchone()
        ph = _hasher()
        stored = r[0] if r is not None else _DUMMY_HASH()
        try:
            ok = ph.verify(stored, password or "")
        except (VerificationError, InvalidHashError):
            ok = False
        return self.user(name) if ok and r is not None else None


_dummy: list[str] = []


def _DUMMY_HASH() -> str:  # noqa: N802 - a constant computed once
    if not _dummy:
        _dummy.append(_hasher().hash("not a password of anyone"))
    return _dummy[0]
