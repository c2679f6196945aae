"""Models registered in a project, and the per-image scores their background passes leave.

A registered model is a file copied into ``PROJECT/models/`` (so the project carries the
weights its proposals came from) with its hash and what it was trained on. Scores are
replaced per (kind, model) by each pass: they are a cache of a model's opinion, not work
anybody did, so they are not revisioned; the pass itself is audited.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Collection, Iterable
from pathlib import Path
from typing import Any

from dfpe.errors import DfpeError
from dfpe.store.base import StoreBase, audit, now
from dfpe.store.models import ImageScore, ModelRow

MODELS_DIR = "models"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: Names that mean something else wherever a model is asked for: the shipped weights'
#: (``dfpe.model.io.BUILTIN_WEIGHTS``, which a reference resolves first) and "none".
RESERVED = {"default", "default-v1", "orchard", "none"}
_COLS = "name, kind, path, sha256, source, created_at, created_by, info"


class ModelNameError(DfpeError):
    """A model name that cannot be registered (taken, reserved or malformed)."""


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class ModelsMixin(StoreBase):
    def _model_row(self, row: tuple) -> ModelRow:
        name, kind, path, sha, source, created_at, created_by, info = row
        return ModelRow(name, kind, path, Path(os.path.normpath(self.root / path)), sha, source, created_at,
                        created_by, json.loads(info) if info else {})

    def register_model(
        self, name: str, file: str | Path, kind: str, *, source: str = "added", info: dict[str, Any] | None = None,
        actor: str | None = None, replace: bool = False,
    ) -> ModelRow:
        """Copy ``file`` into ``models/`` and register it under ``name`` (refused if taken,
        unless ``replace``). The copy is written beside its final name and renamed in."""
        if not _NAME.match(name) or name.lower() in RESERVED:
            raise ModelNameError(
                f"{name!r} cannot name a model: use letters, digits, '.', '_' or '-' (at most 64), and not "
                + ", ".join(sorted(RESERVED)))
        src = Path(file)
        if not src.is_file():
            raise ModelNameError(f"{src}: no such model file")
        if not replace and self.model(name) is not None:
            raise ModelNameError(f"a model named {name!r} is already registered in {self.root} (choose another name)")
        dest_dir = self.root / MODELS_DIR
        dest_dir.mkdir(parents=True, exist_ok=True)
        dest = dest_dir / f"{name}{src.suffix.lower()}"
        if src.resolve() != dest.resolve():
            tmp = dest.with_name(dest.name + ".tmp")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dest)
        sha = file_sha256(dest)
        rel = dest.relative_to(self.root).as_posix()
        stamp = now()
        with self.db.write() as conn:
            conn.execute(
                f"INSERT INTO models ({_COLS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (name) DO UPDATE SET "
                "kind = excluded.kind, path = excluded.path, sha256 = excluded.sha256, source = excluded.source, "
                "created_at = excluded.created_at, created_by = excluded.created_by, info = excluded.info",
                (name, kind, rel, sha, source, stamp, actor, json.dumps(info or {}, default=str)),
            )
            audit(conn, "register_model", actor=actor, detail={"name": name, "kind": kind, "sha256": sha, "source": source})
        found = self.model(name)
        assert found is not None
        return found

    def model(self, name: str) -> ModelRow | None:
        row = self.db.conn.execute(f"SELECT {_COLS} FROM models WHERE name = ?", (name,)).fetchone()
        return None if row is None else self._model_row(row)

    def models(self) -> list[ModelRow]:
        """Every registered model, newest first."""
        rows = self.db.conn.execute(f"SELECT {_COLS} FROM models ORDER BY created_at DESC, name").fetchall()
        return [self._model_row(r) for r in rows]

    def remove_model(self, name: str, actor: str | None = None) -> None:
        """Unregister (the file stays in ``models/``: proposals still name it)."""
        with self.db.write() as conn:
            if conn.execute("DELETE FROM models WHERE name = ?", (name,)).rowcount == 0:
                raise ModelNameError(f"no model named {name!r} in {self.root}")
            audit(conn, "remove_model", actor=actor, detail={"name": name})

    # -- scores of a model's background pass ------------------------------------------
    def put_image_scores(self, kind: str, model_name: str, scores: Iterable[tuple[int, float, dict[str, Any]]],
                         *, clear: bool = False) -> int:
        """Store (image id, score, detail) rows of one pass; ``clear`` drops the pass's old rows first."""
        stamp = now()
        rows = [(kind, model_name, int(i), float(s), json.dumps(d, default=float) if d else None, stamp) for i, s, d in scores]
        with self.db.write() as conn:
            if clear:
                conn.execute("DELETE FROM image_scores WHERE kind = ? AND model_name = ?", (kind, model_name))
            conn.executemany(
                "INSERT INTO image_scores (kind, model_name, image_id, score, detail, computed_at) VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (kind, model_name, image_id) DO UPDATE SET score = excluded.score, "
                "detail = excluded.detail, computed_at = excluded.computed_at",
                rows,
            )
        return len(rows)

    def image_scores(self, kind: str, model_name: str, limit: int = 100, offset: int = 0,
                     state: str | None = None, above: float | None = None,
                     exclude: Collection[int] = ()) -> list[ImageScore]:
        """Highest score first; ``state`` keeps images in that state now (e.g. still unlabelled),
        ``above`` those scoring more than it, ``exclude`` leaves those images out."""
        join, args = "", [kind, model_name]
        if state is not None:
            join = " JOIN images i ON i.id = s.image_id AND i.state = ?"
            args = [state, *args]
        where, wargs = _ranked_where(above, exclude)
        rows = self.db.conn.execute(
            f"SELECT s.image_id, s.score, s.detail FROM image_scores s{join} WHERE s.kind = ? AND s.model_name = ?{where} "
            "ORDER BY s.score DESC, s.image_id LIMIT ? OFFSET ?",
            [*args, *wargs, int(limit), int(offset)],
        ).fetchall()
        return [ImageScore(i, s, json.loads(d) if d else {}) for i, s, d in rows]

    # A ranking as a list to step through (the app's "QC" filter): highest score first, ties
    # by image id; the same ``above`` / ``exclude`` as image_scores; keyset queries on the
    # image_scores_rank index, so a step costs the same deep in a long ranking.
    def ranked_count(self, kind: str, model_name: str, above: float | None = None, exclude: Collection[int] = ()) -> int:
        where, wargs = _ranked_where(above, exclude)
        return self.db.conn.execute(
            f"SELECT count(*) FROM image_scores s WHERE s.kind = ? AND s.model_name = ?{where}",
            [kind, model_name, *wargs]).fetchone()[0]

    def _ranked_score(self, kind: str, model_name: str, image_id: int, above: float | None,
                      exclude: Collection[int]) -> float | None:
        """The image's score if it is in the list, else None."""
        where, wargs = _ranked_where(above, exclude)
        row = self.db.conn.execute(
            f"SELECT s.score FROM image_scores s WHERE s.kind = ? AND s.model_name = ? AND s.image_id = ?{where}",
            [kind, model_name, int(image_id), *wargs]).fetchone()
        return None if row is None else float(row[0])

    def ranked_neighbour(self, kind: str, model_name: str, image_id: int | None, step: int = 1,
                         above: float | None = None, exclude: Collection[int] = ()) -> int | None:
        """The image id ``step`` places after (before, for step < 0) ``image_id`` in the ranking;
        an image not in the list (or None) starts from the top (the bottom for step < 0).
        None past the end."""
        where, wargs = _ranked_where(above, exclude)
        score = None if image_id is None else self._ranked_score(kind, model_name, image_id, above, exclude)
        if score is None:
            cmp, cargs = "", []
        elif step > 0:
            cmp, cargs = " AND (s.score < ? OR (s.score = ? AND s.image_id > ?))", [score, score, int(image_id)]
        else:
            cmp, cargs = " AND (s.score > ? OR (s.score = ? AND s.image_id < ?))", [score, score, int(image_id)]
        order = "s.score DESC, s.image_id ASC" if step > 0 else "s.score ASC, s.image_id DESC"
        row = self.db.conn.execute(
            f"SELECT s.image_id FROM image_scores s WHERE s.kind = ? AND s.model_name = ?{where}{cmp} "
            f"ORDER BY {order} LIMIT 1 OFFSET ?",
            [kind, model_name, *wargs, *cargs, max(1, abs(int(step))) - 1]).fetchone()
        return None if row is None else int(row[0])

    def ranked_index(self, kind: str, model_name: str, image_id: int, above: float | None = None,
                     exclude: Collection[int] = ()) -> int | None:
        """The image's 0-based position in the ranking, None if it is not in it."""
        score = self._ranked_score(kind, model_name, image_id, above, exclude)
        if score is None:
            return None
        where, wargs = _ranked_where(above, exclude)
        return self.db.conn.execute(
            f"SELECT count(*) FROM image_scores s WHERE s.kind = ? AND s.model_name = ?{where} "
            "AND (s.score > ? OR (s.score = ? AND s.image_id < ?))",
            [kind, model_name, *wargs, score, score, int(image_id)]).fetchone()[0]

    def scored_image_ids(self, kind: str, model_name: str) -> set[int]:
        rows = self.db.conn.execute("SELECT image_id FROM image_scores WHERE kind = ? AND model_name = ?",
                                    (kind, model_name)).fetchall()
        return {r[0] for r in rows}


def _ranked_where(above: float | None, exclude: Collection[int]) -> tuple[str, list[Any]]:
    """The ``AND …`` that keeps scores above ``above`` and drops the ``exclude`` images."""
    sql, args = "", []
    if above is not None:
        sql, args = " AND s.score > ?", [float(above)]
    ids = sorted({int(i) for i in exclude})
    if ids:
        sql += f" AND s.image_id NOT IN ({', '.join('?' * len(ids))})"
        args += ids
    return sql, args
