"""The folders a LabelMe import resolves each imagePath against: the outermost ones only (a
project's image folders lie under its root, and checking every file against each of 500 made
the import of 20,000 files three times slower at 500,000 images than at 200,000)."""

from __future__ import annotations

from pathlib import Path

from dfpe.store.importexport import _outermost


def test_nested_roots_collapse_to_the_outermost(tmp_path: Path) -> None:
    project = tmp_path / "proj"
    dirs = [project / "images" / f"batch_{i:03d}" for i in range(50)]
    outside = tmp_path / "photos"
    for d in [*dirs, outside]:
        d.mkdir(parents=True)
    got = _outermost([*dirs, project, outside, project / "images"])
    assert sorted(got) == sorted([project.resolve(), outside.resolve()])


def test_a_root_reached_through_a_link_counts_as_its_target(tmp_path: Path) -> None:
    real = tmp_path / "real"
    (real / "sub").mkdir(parents=True)
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    assert _outermost([link / "sub", real]) == [real.resolve()]
    assert sorted(_outermost([tmp_path / "a_sibling", real / "sub"])) == sorted([(tmp_path / "a_sibling").resolve(), (real / "sub").resolve()])
