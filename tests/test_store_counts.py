"""``image_count`` reads the trigger-kept counts where they hold a filter: it must still say
what the list holds, for every filter, after every kind of change, on both backends."""

from __future__ import annotations

from pathlib import Path

from dfpe.store import Project
from dfpe.store.images import FILTERS

from .store_fixtures import fruit, write_image


def _agree(p: Project) -> None:
    for flt in FILTERS:
        for who in (None, "alice", "bob", "carol", "consensus"):
            if flt == "mine" and who is None:
                continue
            listed = len(p.page(flt, who, limit=10_000))
            assert p.image_count(flt, who) == listed, (flt, who)


def test_image_count_agrees_with_the_list_for_every_filter(tmp_path: Path, new_project) -> None:
    imgs = tmp_path / "imgs"
    for i in range(6):
        write_image(imgs / f"a{i}.jpg", 320, 240, seed=i)
    p = new_project(tmp_path / "proj", [imgs], progress=False)
    ids = [r.id for r in p.page()]
    _agree(p)
    a = p.save(ids[0], "alice", [fruit(10)], None)
    p.save(ids[1], "alice", [fruit(10)], None)
    b = p.save(ids[1], "bob", [fruit(12)], None)
    p.save(ids[2], "bob", [fruit(12)], None)
    _agree(p)
    p.undo(ids[2], "bob")  # back to nothing: no longer bob's
    d = p.open_dispute(ids[1], "iou", {}, p.head(ids[1], "alice").id, b.id, 5)
    _agree(p)
    p.resolve_dispute(d, "carol", [fruit(11)], "settled")  # a consensus head: done
    p.update_settings(second_pass_fraction=1.0)  # every labelled-once image asks for a second pass
    _agree(p)
    (imgs / "a5.jpg").unlink()
    p.check_integrity(progress=False)  # a missing file: problems
    p.save(ids[0], "alice", [fruit(20)], a.id)
    _agree(p)
    assert p.image_count("problems") == 1 and p.image_count("done") == 1
    assert p.image_count("mine", "consensus") == 1  # consensus has a head, though the counts leave it out
