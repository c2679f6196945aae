"""Front/back read from the image and its mirror image (``Predictor(flip_orientation=True)``).

A mirror leaves which pole is nearer the camera unchanged, so with the two readings averaged
the orientation map of a mirrored photo is exactly the mirrored map of the photo; read once,
the network's two readings differ. The shipped weights on sample_data's renders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dfpe.imageio import read_image
from dfpe.model.data import letterbox, to_tensor
from dfpe.model.predict import Predictor

SAMPLE = Path(__file__).resolve().parent.parent / "sample_data" / "images"


def _canvases() -> torch.Tensor:
    paths = sorted(SAMPLE.glob("*.jpg"))[:2]
    assert len(paths) == 2, "sample_data/images is empty"
    return to_tensor([letterbox(read_image(p), 320, square=True)[0] for p in paths])


def _gap(pred: Predictor, x: torch.Tensor) -> float:
    a = pred.head_maps(x)["orient"]
    b = pred.head_maps(x.flip(-1))["orient"].flip(-1)
    return float((a - b).abs().max() / a.abs().max())


def test_the_mirror_average_makes_the_orientation_map_mirror_symmetric() -> None:
    x = _canvases()
    on = Predictor("default", flip_orientation=True, precision="fp32")
    off = Predictor("default", flip_orientation=False, precision="fp32")
    assert _gap(on, x) < 1e-4
    assert _gap(off, x) > 0.05  # the network alone is not mirror-symmetric
    # The other maps are the image's own reading.
    mo, mf = on.head_maps(x), off.head_maps(x)
    assert all(torch.allclose(mo[k], mf[k], atol=1e-5) for k in mf if k != "orient")
    assert not torch.allclose(mo["orient"], mf["orient"], atol=1e-3)
    assert np.isfinite(mo["orient"].numpy()).all()


def test_the_cli_reads_once_with_no_mirror(tmp_path: Path) -> None:
    """``--no-mirror`` reaches the detector: the same fruits and poles, front/back read once."""
    import json

    from typer.testing import CliRunner

    from dfpe.cli import app
    from dfpe.model.registry import load

    assert load("default", None).detector.flip_orientation
    assert not load("default", None, mirror=False).detector.flip_orientation
    image = sorted(SAMPLE.glob("*.jpg"))[0]
    runner = CliRunner()
    shapes = {}
    for flag in ("--mirror", "--no-mirror"):
        res = runner.invoke(app, ["predict", "default", str(image), "--out", str(tmp_path / flag), flag])
        assert res.exit_code == 0, res.output
        doc = json.loads((tmp_path / flag / f"{image.stem}.json").read_text())
        shapes[flag] = sorted((s["label"], s["shape_type"]) for s in doc["shapes"] if s["shape_type"] == "point")
    assert len(shapes["--mirror"]) == len(shapes["--no-mirror"]) > 0
