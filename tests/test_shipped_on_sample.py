"""Issue 14: the shipped weights load and predict on sample_data with the new renderer's look.

The default weights (trained on renderer v2) on sample_data/ (rendered with v2): at the
default confidence of 0.3 they find nearly every fruit alice labelled, at IoU ≥ 0.5, and
propose few boxes beyond them (unlabelled unripe fruit, bracts, leaves are such boxes).
Measured on all 20 of alice's images when sample_data moved to v2: 58 of 58 fruits found,
14 boxes on no fruit of hers (0.70 per image). The test predicts her close-ups and her
first field frame (a 1920×1080 frame costs the pyramid about nine close-ups) and holds
them to bars with a margin: ≥ 90 % found, ≤ 1.5 unmatched boxes per image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dfpe.formats.labelme import read_labelme
from dfpe.imageio import read_image
from dfpe.model.evaluate import match
from dfpe.model.io import DEFAULT_WEIGHTS
from dfpe.synth import read_truth

SAMPLE = Path(__file__).resolve().parent.parent / "sample_data"
MIN_RECALL = 0.9
MAX_UNMATCHED_PER_IMAGE = 1.5


@pytest.fixture(scope="module")
def alice() -> list[tuple[str, np.ndarray]]:
    files = sorted((SAMPLE / "labels" / "alice").glob("*.json"))
    if not files:
        pytest.fail("sample_data/labels/alice is empty: dfpe synth-sample sample_data")
    out = []
    for f in files:
        ann = read_labelme(f, roots=[SAMPLE]).annotation
        out.append((f.stem, np.array([x.box.as_tuple() for x in ann.fruits], np.float64).reshape(-1, 4)))
    return out


def test_sample_data_has_the_new_renderers_look(alice) -> None:
    assert {read_truth(SAMPLE / "truth" / f"{name}.json").renderer for name, _ in alice} == {"v2"}


@pytest.mark.slow
def test_the_default_weights_find_alices_fruits_on_sample_data(alice) -> None:
    from dfpe.model.predict import Predictor

    assert DEFAULT_WEIGHTS.is_file()
    width = {name: read_truth(SAMPLE / "truth" / f"{name}.json").camera.width for name, _ in alice}
    field = [(n, t) for n, t in alice if width[n] > 640]
    chosen = [(n, t) for n, t in alice if width[n] <= 640] + field[:1]
    assert field and len(chosen) > len(field[:1])
    p = Predictor("default", device="cpu", score_threshold=0.3)
    found = total = unmatched = 0
    for name, truth in chosen:
        det = p.predict([read_image(SAMPLE / "images" / f"{name}.jpg")])[0]
        det = det.select(det.scores >= 0.3)
        gi, _ = match(truth, det.boxes, min_iou=0.5)
        found, total, unmatched = found + len(gi), total + len(truth), unmatched + len(det) - len(gi)
    print(f"{found} of {total} of alice's fruits found, {unmatched} boxes on none, in {len(chosen)} images")
    assert total > 0 and found / total >= MIN_RECALL, f"{found} of {total} of alice's fruits found at IoU >= 0.5"
    assert unmatched / len(chosen) <= MAX_UNMATCHED_PER_IMAGE, f"{unmatched} boxes on no fruit of alice's in {len(chosen)} images"
