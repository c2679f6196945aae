"""Opening a plain folder (laid out like ``sample_data/``) as a project.

``FOLDER/images/`` (any image extensions, nested folders allowed; a sub-folder is a split
group), ``FOLDER/labels/<annotator>/*.json`` (LabelMe, one folder per annotator) and an
optional ``FOLDER/truth/`` (synthetic ground truth: left alone, it is not anybody's
annotation). On first use the database is built from the files — images registered, each
annotator's files imported as that annotator's first revision — and from then on the
database is the source of truth (edits go to it, not back to the JSON files; new images
need ``dfpe add-images``).

The build runs under a file lock and into a temporary database that is renamed into place
only when complete, so two processes opening the folder at once build it once, and a
build that is killed leaves no half-built project behind.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
from pathlib import Path

from dfpe.store.db import StoreError

log = logging.getLogger("dfpe.store")


def is_plain_folder(path: Path) -> bool:
    return (Path(path) / "images").is_dir()


def build_from_folder(path: Path, progress: bool = False) -> dict:
    """Create ``FOLDER/.dfpe/project.sqlite`` from the folder's files; returns a build report."""
    from dfpe.store.project import DB_DIR, Project, db_path_of

    root = Path(path)
    (root / DB_DIR).mkdir(exist_ok=True)
    final = db_path_of(root)
    lock_path = root / DB_DIR / "build.lock"
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if final.exists():  # somebody else built it while we waited
            return {}
        tmp = final.with_name(f"{final.name}.building-{os.getpid()}")
        for suffix in ("", "-wal", "-shm"):
            Path(str(tmp) + suffix).unlink(missing_ok=True)
        project = Project.init(root, [root / "images"], progress=progress, db_file=tmp)
        try:
            report: dict = {"images": str(project.image_count()), "annotators": {}}
            labels = root / "labels"
            if labels.is_dir():
                for sub in sorted(p for p in labels.iterdir() if p.is_dir() and not p.name.startswith(".")):
                    r = project.import_labelme(sub, annotator=sub.name, strict=False, progress=progress)
                    report["annotators"][sub.name] = {
                        "imported": r.imported,
                        "rejected": [list(x) for x in r.rejected],
                        "warnings": len(r.warnings),
                    }
                    for path_, reason in r.rejected:
                        log.warning("%s: not imported: %s", path_, reason)
            with project.db.write() as conn:
                conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('folder_build', ?)", (json.dumps(report),))
            project.db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except BaseException:
            project.close()
            for suffix in ("", "-wal", "-shm"):
                Path(str(tmp) + suffix).unlink(missing_ok=True)
            raise
        project.close()
        if Path(str(tmp) + "-wal").exists() and Path(str(tmp) + "-wal").stat().st_size:
            raise StoreError(f"{tmp}: write-ahead log not checkpointed; refusing to move the database into place")
        for suffix in ("-wal", "-shm"):
            Path(str(tmp) + suffix).unlink(missing_ok=True)
        os.replace(tmp, final)
        return report
