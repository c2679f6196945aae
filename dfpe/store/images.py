"""Registering images, finding them (filters, paging, next/previous), and checking they are intact.

Images stay where they are; the store keeps their path relative to the project root, their
SHA-256, their size after EXIF orientation and their split group (the sub-folder of the
folder they were added from; NULL for images directly in it, which makes each such image
its own group). Every listing is an indexed SQL query: nothing is loaded wholesale.
Order is registration order (each ``add_images`` batch sorted by path).
"""

from __future__ import annotations

import os
import sqlite3
import stat
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dfpe.errors import DfpeError
from dfpe.store.base import IMAGE_COLS, NotFoundError, StoreBase, audit, now
from dfpe.store.models import CONSENSUS, ImageRow
from dfpe.store.state import second_pass_selected

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})

#: Filters for ``page``/``neighbour``/``index_of``.
FILTERS = ("all", "unlabelled", "labelled", "mine", "needs_second_pass", "disputed", "done", "problems")


@dataclass
class AddSummary:
    """What ``add_images`` did, file by file where it was not a plain addition."""

    added: int = 0
    unchanged: int = 0
    #: (old path, new path): a registered image whose file vanished, found again by hash.
    moved: list[tuple[str, str]] = field(default_factory=list)
    #: (path, path already registered with the same bytes): not registered twice.
    duplicates: list[tuple[str, str]] = field(default_factory=list)
    #: Registered paths whose bytes no longer match the stored hash (flagged 'changed').
    changed: list[str] = field(default_factory=list)
    #: (path, reason): not an image, corrupt, truncated, unreadable.
    rejected: list[tuple[str, str]] = field(default_factory=list)
    #: (path, reason): not a regular file (FIFO, socket, device), so never opened.
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def __str__(self) -> str:
        return (
            f"{self.added} added, {self.unchanged} already registered, {len(self.moved)} moved, "
            f"{len(self.duplicates)} duplicates skipped, {len(self.changed)} changed on disk, "
            f"{len(self.rejected)} rejected" + (f", {len(self.skipped)} not regular files skipped" if self.skipped else "")
        )


@dataclass
class IntegrityReport:
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    changed: list[str] = field(default_factory=list)
    #: Paths flagged before that are fine again.
    restored: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.missing and not self.changed

    def __str__(self) -> str:
        return (
            f"{self.checked} checked: {len(self.missing)} missing, {len(self.changed)} changed, "
            f"{len(self.restored)} restored"
        )


@dataclass(frozen=True)
class NewImage:
    """An image to register without touching the disk (bulk loads, tests, benchmarks)."""

    path: str
    width: int
    height: int
    sha256: str
    group: str | None = None
    file_size: int | None = None
    file_mtime: int | None = None


def iter_image_files(folder: Path, not_regular: list[tuple[str, str]] | None = None) -> Iterator[Path]:
    """Image files under ``folder`` (any depth, hidden folders skipped), sorted.

    Only regular files (or links to them): opening a FIFO named ``x.jpg`` would block
    forever. Others are left out, and listed in ``not_regular`` when it is given.
    """
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if not name.startswith(".") and os.path.splitext(name)[1].lower() in IMAGE_EXTENSIONS:
                path = os.path.join(dirpath, name)
                try:
                    regular = stat.S_ISREG(os.stat(path).st_mode)
                except OSError:
                    regular = True  # a dangling link: the reader names the problem
                if regular:
                    yield Path(path)
                elif not_regular is not None:
                    not_regular.append((path, "not a regular file (a FIFO, socket or device); skipped"))


def _filter_sql(filter: str, annotator: str | None) -> tuple[str, str, list[Any], str]:
    """(FROM, WHERE, args, the image-id column to order by) for a filter.

    Every filter is answered from one index alone (images_state, images_integrity or
    heads_annotator), so paging and next/previous never touch the table rows they skip.
    """
    if filter == "all":
        return "images i", "1 = 1", [], "i.id"
    if filter in ("unlabelled", "labelled", "disputed", "done"):
        return "images i", "i.state = ?", [filter], "i.id"
    if filter == "needs_second_pass":
        if annotator:  # waiting for *this* person: somebody else is its one labeller
            return "images i", "i.state = 'second_pass' AND i.sole_annotator != ?", [annotator], "i.id"
        return "images i", "i.state = 'second_pass'", [], "i.id"
    if filter == "mine":
        if not annotator:
            raise DfpeError("filter 'mine' needs an annotator")
        return "heads h", "h.annotator = ? AND h.revision_id IS NOT NULL", [annotator], "h.image_id"
    if filter == "problems":
        return "images i", "i.integrity != 'ok'", [], "i.id"
    raise DfpeError(f"unknown filter {filter!r}; expected one of {', '.join(FILTERS)}")


def _stats_keys(filter: str, annotator: str | None) -> tuple[str, ...]:
    """The ``stats`` rows whose sum is ``filter``'s count (none: the counts do not hold it).

    The rows are kept by triggers in the same transaction as every change (``db._V4``), so
    they agree with a count at any snapshot (the store's tests check ``status_counts`` so)."""
    if filter == "all":
        return ("images",)
    if filter in ("unlabelled", "labelled", "disputed", "done"):
        return (f"state:{filter}",)
    if filter == "needs_second_pass" and not annotator:
        return ("state:second_pass",)
    if filter == "problems":
        return ("integrity:missing", "integrity:changed")
    if filter == "mine" and annotator and annotator != CONSENSUS:  # the counts leave consensus out
        return (f"labelled_by:{annotator}",)
    return ()


def _rows_of(picks: str) -> str:
    """The image rows of the ids ``picks`` selects (as ``pick``), in that order: one statement,
    so one snapshot without a transaction and one round trip on PostgreSQL."""
    cols = ", ".join(f"m.{c.strip()}" for c in IMAGE_COLS.split(","))
    return f"SELECT {cols} FROM ({picks}) s JOIN images m ON m.id = s.pick ORDER BY s.pick"


class ImagesMixin(StoreBase):
    # -- registering -------------------------------------------------------------------
    def add_images(self, dirs: Sequence[str | Path], progress: bool = True, actor: str | None = None) -> AddSummary:
        """Register every image under ``dirs`` (hash and EXIF size read here), in one transaction.

        Already registered paths are checked against their hash; a file whose registered
        twin vanished is recorded as moved; the same bytes under a second path are reported
        as a duplicate and not registered twice; unreadable files are rejected with reasons.
        """
        from dfpe.errors import ImageError
        from dfpe.imageio import inspect_image

        summary = AddSummary()
        files: list[tuple[Path, str | None]] = []
        for d in dirs:
            folder = Path(d).resolve()
            if not folder.is_dir():
                raise DfpeError(f"{d}: not a folder")
            for f in iter_image_files(folder, summary.skipped):
                rel_parent = f.parent.relative_to(folder).as_posix()
                files.append((f, None if rel_parent == "." else rel_parent))
        records: list[NewImage] = []
        for f, group in _progress(files, progress, "checking images"):
            try:
                st = f.stat()
                # Decoded in full once: a truncated file is refused here, not in the app.
                w, h, sha = inspect_image(f)
            except ImageError as exc:
                summary.rejected.append((str(f), exc.reason))
                continue
            except OSError as exc:
                summary.rejected.append((str(f), str(exc)))
                continue
            records.append(NewImage(self._relpath(f), w, h, sha, group, st.st_size, st.st_mtime_ns))
        self._register(records, summary, actor, check_disk=True)
        return summary

    def register_images(self, images: Iterable[NewImage], actor: str | None = None) -> AddSummary:
        """Register images from known metadata without reading files (bulk loads, benchmarks)."""
        summary = AddSummary()
        self._register(list(images), summary, actor, check_disk=False)
        return summary

    def _relpath(self, path: Path) -> str:
        return Path(os.path.relpath(path, self.root)).as_posix()

    def _register(self, records: list[NewImage], summary: AddSummary, actor: str | None, check_disk: bool) -> None:
        settings = self.settings  # type: ignore[attr-defined]
        frac, seed = settings.second_pass_fraction, settings.second_pass_seed
        stamp = now()
        with self.db.write() as conn:
            for r in records:
                row = conn.execute("SELECT id, sha256, integrity FROM images WHERE path = ?", (r.path,)).fetchone()
                if row is not None:
                    if row[1] == r.sha256:
                        summary.unchanged += 1
                        if row[2] != "ok":
                            conn.execute("UPDATE images SET integrity = 'ok' WHERE id = ?", (row[0],))
                            audit(conn, "integrity_ok", actor=actor, image_id=row[0], detail={"path": r.path})
                    else:
                        summary.changed.append(r.path)
                        if row[2] != "changed":
                            conn.execute("UPDATE images SET integrity = 'changed' WHERE id = ?", (row[0],))
                            audit(conn, "integrity_changed", actor=actor, image_id=row[0],
                                  detail={"path": r.path, "sha256": r.sha256, "registered": row[1]})
                    continue
                twins = conn.execute("SELECT id, path, integrity FROM images WHERE sha256 = ?", (r.sha256,)).fetchall()
                gone = [t for t in twins if t[2] == "missing" or (check_disk and not (self.root / t[1]).exists())]
                if gone:
                    old_id, old_path = gone[0][0], gone[0][1]
                    conn.execute(
                        "UPDATE images SET path = ?, integrity = 'ok', file_size = ?, file_mtime = ? WHERE id = ?",
                        (r.path, r.file_size, r.file_mtime, old_id),
                    )
                    audit(conn, "image_moved", actor=actor, image_id=old_id, detail={"from": old_path, "to": r.path})
                    summary.moved.append((old_path, r.path))
                    continue
                if twins:
                    summary.duplicates.append((r.path, twins[0][1]))
                    continue
                conn.execute(
                    "INSERT INTO images (path, sha256, width, height, grp, file_size, file_mtime, added_at, second_pass) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (r.path, r.sha256, r.width, r.height, r.group, r.file_size, r.file_mtime, stamp,
                     int(second_pass_selected(r.sha256, frac, seed))),
                )
                summary.added += 1
            audit(conn, "add_images", actor=actor, detail={
                "added": summary.added, "unchanged": summary.unchanged, "moved": len(summary.moved),
                "duplicates": len(summary.duplicates), "changed": len(summary.changed),
                "rejected": len(summary.rejected)})

    # -- looking up --------------------------------------------------------------------
    def image_count(self, filter: str = "all", annotator: str | None = None) -> int:
        """How many images ``filter`` lists: from the trigger-kept counts where they hold it (a row
        or two, whatever the project's size), else counted."""
        src, where, args, _ = _filter_sql(filter, annotator)
        keys = _stats_keys(filter, annotator)
        if keys:
            return self.db.conn.execute(f"SELECT coalesce(sum(n), 0) FROM stats WHERE key IN ({', '.join('?' * len(keys))})",
                                        keys).fetchone()[0]
        return self.db.conn.execute(f"SELECT count(*) FROM {src} WHERE {where}", args).fetchone()[0]

    def image(self, image_id: int) -> ImageRow:
        row = self.db.conn.execute(f"SELECT {IMAGE_COLS} FROM images WHERE id = ?", (int(image_id),)).fetchone()
        if row is None:
            raise NotFoundError(f"{self.root}: no image with id {image_id}")
        return self._image_row(row)

    def image_by_path(self, path: str) -> ImageRow | None:
        """The image registered under this path (relative to the project, POSIX) or None."""
        row = self.db.conn.execute(f"SELECT {IMAGE_COLS} FROM images WHERE path = ?", (path,)).fetchone()
        return None if row is None else self._image_row(row)

    def image_by_sha256(self, sha256: str) -> ImageRow | None:
        row = self.db.conn.execute(f"SELECT {IMAGE_COLS} FROM images WHERE sha256 = ? ORDER BY id LIMIT 1", (sha256,)).fetchone()
        return None if row is None else self._image_row(row)

    def image_path(self, image_id: int) -> Path:
        """Absolute path of the image file (it may be missing: see ``verify_image``)."""
        return self.image(image_id).abs_path

    def _rows_by_id(self, ids: list[int]) -> list[ImageRow]:
        rows: dict[int, tuple] = {}
        for k in range(0, len(ids), 900):
            chunk = ids[k:k + 900]
            q = ",".join("?" * len(chunk))
            rows.update((r[0], r) for r in self.db.conn.execute(f"SELECT {IMAGE_COLS} FROM images WHERE id IN ({q})", chunk))
        return [self._image_row(rows[i]) for i in ids if i in rows]

    def page(self, filter: str = "all", annotator: str | None = None, offset: int = 0, limit: int = 100,
             after_id: int | None = None) -> list[ImageRow]:
        """Images matching ``filter`` in project order, ``limit`` of them from ``offset``.

        The cost of ``offset`` grows with it (an index walk, ~0.1 µs a row); to scroll, pass
        the last id shown as ``after_id`` instead (then ``offset`` counts from there).
        """
        src, where, args, idc = _filter_sql(filter, annotator)
        limit = max(0, int(limit))
        if after_id is not None:
            where, args = f"{where} AND {idc} > ?", [*args, int(after_id)]
        rows = self.db.conn.execute(
            _rows_of(f"SELECT {idc} AS pick FROM {src} WHERE {where} ORDER BY {idc} LIMIT ? OFFSET ?"),
            (*args, limit, max(0, int(offset))),
        ).fetchall()
        return [self._image_row(r) for r in rows]

    def neighbour(self, image_id: int | None, step: int = 1, filter: str = "all", annotator: str | None = None) -> ImageRow | None:
        """The next (``step`` > 0) or previous image after ``image_id`` that matches ``filter``.

        ``image_id`` None starts from the beginning (or, for step < 0, the end). The current
        image need not match the filter itself. Returns None at the end of the list.
        """
        src, where, args, idc = _filter_sql(filter, annotator)
        n = max(1, abs(int(step)))
        if image_id is None:
            cmp, cargs = "1 = 1", []
        else:
            cmp, cargs = (f"{idc} > ?" if step > 0 else f"{idc} < ?"), [int(image_id)]
        order = "ASC" if step > 0 else "DESC"
        row = self.db.conn.execute(
            _rows_of(f"SELECT {idc} AS pick FROM {src} WHERE {where} AND {cmp} ORDER BY {idc} {order} LIMIT 1 OFFSET ?"),
            (*args, *cargs, n - 1),
        ).fetchone()
        return None if row is None else self._image_row(row)

    def contains(self, image_id: int, filter: str = "all", annotator: str | None = None) -> bool:
        """Whether the image is in ``filter``'s list (one index probe, unlike ``index_of``)."""
        src, where, args, idc = _filter_sql(filter, annotator)
        sql = f"SELECT 1 FROM {src} WHERE {where} AND {idc} = ?"
        return self.db.conn.execute(sql, (*args, int(image_id))).fetchone() is not None

    def index_of(self, image_id: int, filter: str = "all", annotator: str | None = None) -> int | None:
        """Position (0-based) of the image in ``filter``'s list, None if it is not in it.

        It counts the rows before the image, so it costs more the deeper the image lies in a
        big filter; callers that step through a list should carry the index instead.
        """
        if not self.contains(image_id, filter, annotator):
            return None
        src, where, args, idc = _filter_sql(filter, annotator)
        conn = self.db.conn
        return conn.execute(f"SELECT count(*) FROM {src} WHERE {where} AND {idc} < ?", (*args, int(image_id))).fetchone()[0]

    def find(self, name_substring: str, limit: int = 50) -> list[ImageRow]:
        """Images whose path contains the text (case-insensitive), in project order."""
        pattern = "%" + name_substring.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
        rows = self.db.conn.execute(
            f"SELECT {IMAGE_COLS} FROM images WHERE path LIKE ? ESCAPE '\\' ORDER BY id LIMIT ?", (pattern, int(limit))
        ).fetchall()
        return [self._image_row(r) for r in rows]

    def iter_images(self, batch: int = 2000) -> Iterator[ImageRow]:
        """Every image in project order, fetched in batches (constant memory)."""
        last = 0
        while True:
            rows = self.db.conn.execute(
                f"SELECT {IMAGE_COLS} FROM images WHERE id > ? ORDER BY id LIMIT ?", (last, batch)
            ).fetchall()
            if not rows:
                return
            for r in rows:
                yield self._image_row(r)
            last = rows[-1][0]

    # -- status ------------------------------------------------------------------------
    def status_counts(self, exact: bool = False) -> dict[str, Any]:
        """Project counts. Read from the trigger-kept ``stats`` table (a few rows, whatever the
        project's size); ``exact`` recomputes them by scanning instead (they must agree)."""
        if exact:
            with self.db.read() as conn:
                stats = _scan_stats(conn)
                revisions = conn.execute("SELECT max(id) FROM revisions").fetchone()[0] or 0
        else:  # one statement, so one snapshot without a transaction: one round trip on PostgreSQL
            stats = dict(self.db.conn.execute(
                "SELECT key, n FROM stats UNION ALL "
                "SELECT ' revisions', coalesce(max(id), 0) FROM revisions").fetchall())
            revisions = stats.pop(" revisions")
        states = {s: stats.get(f"state:{s}", 0) for s in ("unlabelled", "labelled", "second_pass", "disputed", "done")}
        labelled_by = {k.split(":", 1)[1]: n for k, n in sorted(stats.items()) if k.startswith("labelled_by:") and n}
        images = stats.get("images", 0)
        return {
            "images": images,
            "states": states,
            "labelled": images - states["unlabelled"],
            "labelled_by": labelled_by,
            "double_annotated": stats.get("double", 0),
            "disputed": states["disputed"],
            "open_disputes": stats.get("open_disputes", 0),
            "consensus": stats.get("consensus", 0),
            "second_pass_selected": stats.get("second_pass", 0),
            "missing": stats.get("integrity:missing", 0),
            "changed": stats.get("integrity:changed", 0),
            "revisions": revisions,
        }

    # -- integrity ---------------------------------------------------------------------
    def verify_image(self, image_id: int) -> ImageRow:
        """Check one image on disk (stat, and re-hash if size or mtime moved) and update its flag."""
        from dfpe.errors import ImageError
        from dfpe.imageio import sha256_of

        conn = self.db.conn
        row = conn.execute(
            "SELECT path, sha256, file_size, file_mtime, integrity FROM images WHERE id = ?", (int(image_id),)
        ).fetchone()
        if row is None:
            raise NotFoundError(f"{self.root}: no image with id {image_id}")
        path, sha, size, mtime, flag = row
        new_flag, new_stat = _check_file(self.root / path, sha, size, mtime, False, sha256_of, ImageError)
        if new_flag != flag or new_stat is not None:
            with self.db.write() as c:
                _apply_flag(c, int(image_id), path, flag, new_flag, new_stat)
        return self.image(image_id)

    def check_integrity(self, rehash: bool = False, progress: bool = True) -> IntegrityReport:
        """Stat every image (re-hash those whose size/mtime moved, or all with ``rehash``); update flags."""
        from dfpe.errors import ImageError
        from dfpe.imageio import sha256_of

        report = IntegrityReport()
        updates: list[tuple[int, str, str, str, tuple[int, int] | None]] = []
        total = self.image_count()
        last = 0
        bar = _bar(total, progress, "checking images")
        while True:
            rows = self.db.conn.execute(
                "SELECT id, path, sha256, file_size, file_mtime, integrity FROM images WHERE id > ? ORDER BY id LIMIT 2000",
                (last,),
            ).fetchall()
            if not rows:
                break
            for id_, path, sha, size, mtime, flag in rows:
                new_flag, new_stat = _check_file(self.root / path, sha, size, mtime, rehash, sha256_of, ImageError)
                report.checked += 1
                if new_flag == "missing":
                    report.missing.append(path)
                elif new_flag == "changed":
                    report.changed.append(path)
                elif flag != "ok":
                    report.restored.append(path)
                if new_flag != flag or new_stat is not None:
                    updates.append((id_, path, flag, new_flag, new_stat))
            last = rows[-1][0]
            if bar is not None:
                bar.update(len(rows))
        if bar is not None:
            bar.close()
        if updates:
            with self.db.write() as conn:
                for u in updates:
                    _apply_flag(conn, *u)
        return report

    def accept_image_change(self, image_id: int, actor: str | None = None) -> ImageRow:
        """Take the file's current bytes as the image (re-hash, re-read size); audited."""
        from dfpe.imageio import image_size, sha256_of

        img = self.image(image_id)
        w, h = image_size(img.abs_path)
        sha = sha256_of(img.abs_path)
        st = img.abs_path.stat()
        with self.db.write() as conn:
            conn.execute(
                "UPDATE images SET sha256 = ?, width = ?, height = ?, file_size = ?, file_mtime = ?, integrity = 'ok' "
                "WHERE id = ?",
                (sha, w, h, st.st_size, st.st_mtime_ns, img.id),
            )
            audit(conn, "image_change_accepted", actor=actor, image_id=img.id,
                  detail={"old_sha256": img.sha256, "sha256": sha, "size": [w, h]})
        return self.image(image_id)


def _scan_stats(conn: sqlite3.Connection) -> dict[str, int]:
    """The ``stats`` table's numbers, recomputed from the rows."""
    out: dict[str, int] = {"images": conn.execute("SELECT count(*) FROM images").fetchone()[0]}
    out.update((f"state:{s}", n) for s, n in conn.execute("SELECT state, count(*) FROM images GROUP BY state"))
    out.update((f"integrity:{s}", n) for s, n in conn.execute("SELECT integrity, count(*) FROM images GROUP BY integrity"))
    d, c, sp = conn.execute("SELECT count(*) FILTER (WHERE n_labelled >= 2), count(*) FILTER (WHERE consensus != 0), "
        "count(*) FILTER (WHERE second_pass != 0) FROM images").fetchone()
    out.update({"double": d or 0, "consensus": c or 0, "second_pass": sp or 0})
    out.update((f"labelled_by:{a}", n) for a, n in conn.execute(
        f"SELECT annotator, count(*) FROM heads WHERE revision_id IS NOT NULL AND annotator != '{CONSENSUS}' "
        "GROUP BY annotator"))
    out["open_disputes"] = conn.execute("SELECT count(*) FROM disputes WHERE status = 'open'").fetchone()[0]
    return out


def _check_file(path: Path, sha: str, size: int | None, mtime: int | None, rehash: bool, sha256_of, ImageError):
    """(flag, (size, mtime) to store or None)."""
    try:
        st = path.stat()
    except OSError:
        return "missing", None
    if not path.is_file():
        return "missing", None
    if not rehash and st.st_size == size and st.st_mtime_ns == mtime:
        return "ok", None
    try:
        actual = sha256_of(path)
    except (ImageError, OSError):
        return "missing", None
    if actual != sha:
        return "changed", None
    return "ok", (st.st_size, st.st_mtime_ns)


def _apply_flag(conn: sqlite3.Connection, image_id: int, path: str, old: str, new: str, stat: tuple[int, int] | None) -> None:
    if stat is not None:
        conn.execute("UPDATE images SET file_size = ?, file_mtime = ? WHERE id = ?", (*stat, image_id))
    if new != old:
        conn.execute("UPDATE images SET integrity = ? WHERE id = ?", (new, image_id))
        audit(conn, f"integrity_{new}", image_id=image_id, detail={"path": path, "was": old})


def _progress(items: list, enabled: bool, desc: str):
    if not enabled or not items:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="file")


def _bar(total: int, enabled: bool, desc: str):
    if not enabled or not total:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="image")
