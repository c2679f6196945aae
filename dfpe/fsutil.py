"""Atomic file writes: a reader never sees a half-written file (DESIGN §8).

The data goes to a temporary file in the destination's own folder (so ``os.replace`` is a
rename on one filesystem, atomic on POSIX and Windows), is flushed and fsync'ed, then
replaces the destination. On any error the temporary file is removed and the destination
is left as it was.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _default_mode() -> int:
    """0o666 minus the umask: what ``open()`` would have given (mkstemp gives 0o600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_MODE = _default_mode()


def make_temp_dir(parent: str | Path, prefix: str) -> Path:
    """A fresh folder in ``parent`` to build a result in before renaming it into place, with
    the mode ``mkdir`` would give (``mkdtemp`` makes it 0o700, and the rename keeps that:
    an export nobody else in the group could read)."""
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o777 & ~mask)
    return path


def atomic_write_bytes(path: str | Path, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, then os.replace)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.chmod(tmp, _MODE)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | Path, text: str, *, encoding: str = "utf-8", fsync: bool = True) -> None:
    """Write ``text`` to ``path`` atomically; see :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode(encoding), fsync=fsync)


def inside(base: str | Path, name: str) -> Path:
    """``base / name`` when it stays inside ``base`` (no absolute path, no ``..``, no symlink out).

    For a folder a client names (the app's export folder): anything else is refused with a
    message that says what is allowed.
    """
    from dfpe.errors import DfpeError

    raw = (name or "").strip()
    root = Path(base).resolve()
    if "\x00" in raw or "\\" in raw:
        raise DfpeError(f"{raw!r}: a folder name inside {root} uses / between parts, no backslashes")
    p = Path(raw)
    if p.is_absolute() or raw.startswith("~"):
        raise DfpeError(f"{raw!r}: give a folder name relative to {root}, not an absolute path")
    if any(part == ".." for part in p.parts):
        raise DfpeError(f"{raw!r}: '..' is not allowed; the folder must be inside {root}")
    target = (root / p).resolve()
    if target != root and root not in target.parents:
        raise DfpeError(f"{raw!r}: leads outside {root} (through a symbolic link)")
    return target
