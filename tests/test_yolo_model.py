"""A user's Ultralytics YOLO-pose model as a DFPE predictor (dfpe.model.yolo).

The fixture (tests/fixtures/yolo/, made by scripts/make_yolo_fixture) is a narrow
YOLO11-pose trained by real Ultralytics on our own Algorithm-1 export of renders, exported
to ONNX, with Ultralytics' own predictions on its images recorded next to it: our decoding
must give the same detections. Tiny ONNX models with a constant output, built here with
the onnx helper API, pin the slot mapping exactly and make the bad models.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from dfpe.errors import FormatError
from dfpe.model.decode import to_fruits
from dfpe.model.yolo import YoloPose, is_ultralytics_checkpoint
from dfpe.schema import Orientation

FIX = Path(__file__).parent / "fixtures" / "yolo"
ONNX = FIX / "dfpe_pose.onnx"
PT = FIX / "dfpe_pose.pt"
RECORD = json.loads((FIX / "dfpe_pose_predictions.json").read_text())
TWO = {0: "fruit_front", 1: "fruit_back"}


def _rgb(name: str) -> np.ndarray:
    """Read as Ultralytics read it when recording (cv2), handed over as RGB."""
    return cv2.imread(str(FIX / name))[..., ::-1].copy()


# --- against real Ultralytics ----------------------------------------------------------


@pytest.fixture(scope="module")
def model() -> YoloPose:
    return YoloPose(ONNX, score_threshold=RECORD["conf"], nms_iou=RECORD["iou"], device="cpu")


def test_fixture_model_is_read_from_its_metadata(model: YoloPose) -> None:
    assert model.layout == "two-class"
    assert model.names == TWO
    assert model.input_shape == (RECORD["imgsz"], RECORD["imgsz"])
    assert (model.name, model.device, model.precision) == ("dfpe_pose", "cpu", "fp32")


def test_onnx_decoding_matches_ultralytics_predict(model: YoloPose) -> None:
    rec = RECORD["onnx"]
    shapes = {tuple(r["shape"]) for r in rec.values()}
    assert (1080, 1920) in shapes and (640, 640) in shapes  # letterbox padding is exercised
    total = 0
    for name, r in rec.items():
        det = model.predict([_rgb(name)])[0]
        cls = np.array(r["classes"], dtype=int)
        assert len(det) == len(cls), name
        total += len(det)
        if not len(det):
            continue
        np.testing.assert_array_equal(det.back, cls == 1, err_msg=name)
        np.testing.assert_allclose(det.boxes, np.array(r["boxes_xyxy"]), atol=1.0, err_msg=name)
        np.testing.assert_allclose(det.scores, np.array(r["confidences"]), atol=1e-3, err_msg=name)
        # Algorithm 1 inverted: front (class 0) reads k1/k2, back (class 1) k3/k4.
        k = np.array(r["keypoints_xy"]).reshape(-1, 4, 2)
        kc = np.array(r["keypoints_conf"]).reshape(-1, 4)
        slots = np.where(cls[:, None] == 1, [2, 3], [0, 1])
        want = np.take_along_axis(k, slots[:, :, None], axis=1)
        np.testing.assert_allclose(det.kps, want, atol=1.0, err_msg=name)
        np.testing.assert_allclose(det.kp_confidence, np.take_along_axis(kc, slots, axis=1), atol=1e-3, err_msg=name)
        np.testing.assert_allclose(det.kp_visible, det.kp_confidence)
        assert np.isnan(det.kp_spread).all()
    assert total >= 5  # the recorded model found fruit: the comparison is not vacuous
    classes = {c for r in rec.values() for c in r["classes"]}
    assert classes == {0, 1}  # both orientations were compared


def test_predict_paths_agrees_with_predict_on_arrays(model: YoloPose) -> None:
    names = sorted(RECORD["onnx"])
    out = list(model.predict_paths([FIX / n for n in names], batch=2))
    assert [p.name for p, _, _ in out] == names
    for (p, hw, det), n in zip(out, names):
        assert list(hw) == RECORD["onnx"][n]["shape"]
        assert len(det) == len(RECORD["onnx"][n]["classes"])  # dfpe.imageio decodes these JPEGs as cv2 does
        fruits = to_fruits(det, annotator="yolo")
        assert [f.orientation is Orientation.back for f in fruits] == det.back.tolist()


def test_the_pt_and_its_onnx_give_the_same_fruits_in_ultralytics() -> None:
    """The recorded peer is the model itself: Ultralytics' .pt predict, letterboxed alike, agrees."""
    for name, r in RECORD["onnx"].items():
        p = RECORD["pt_square"][name]
        assert p["classes"] == r["classes"], name
        np.testing.assert_allclose(p["boxes_xyxy"], r["boxes_xyxy"], atol=1.0)


def test_evaluate_model_runs_with_a_yolo_model(model: YoloPose, tmp_path: Path) -> None:
    from dfpe.model.evaluate import evaluate_model
    from dfpe.model.sources import load_samples
    from dfpe.synth import write_dataset

    write_dataset(tmp_path / "synth", 3, seed=5, size=(640, 640), progress=False)
    samples = [s for s, _ in load_samples(tmp_path / "synth", progress=False)]
    report = evaluate_model(model, samples, batch=2, progress=False, conf=0.05)
    assert 0.0 <= report["pose_tight"]["mAP50"] <= 1.0
    assert report["matched"]["orientation_accuracy"] is None or 0.0 <= report["matched"]["orientation_accuracy"] <= 1.0


# --- decoding pinned on constant-output models -------------------------------------------


def _const_onnx(path: Path, outputs: list[np.ndarray], meta: dict[str, object] | None,
                in_shape: tuple[int | str, ...] = (1, 3, 320, 320)) -> Path:
    """An ONNX model whose outputs are constants, with Ultralytics-style metadata."""
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, list(in_shape))
    nodes, outs = [], []
    for i, val in enumerate(outputs):
        name = f"output{i}"
        nodes.append(helper.make_node("Constant", [], [name], value=numpy_helper.from_array(val.astype(np.float32))))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(val.shape)))
    m = helper.make_model(helper.make_graph(nodes, "g", [inp], outs), opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    if meta is not None:
        helper.set_model_props(m, {k: str(v) for k, v in meta.items()})
    onnx.save(m, str(path))
    return path


def _meta(names: object = TWO, kpt_shape: object = (4, 3), task: str = "pose", **kw: object) -> dict[str, object]:
    return {"task": task, "names": names, "kpt_shape": list(kpt_shape), "imgsz": [320, 320], "stride": 32, **kw}


def _row(xywh: tuple[float, ...], scores: tuple[float, ...], kpts: list[tuple[float, float, float]]) -> list[float]:
    return [*xywh, *scores, *[v for k in kpts for v in k]]


ZERO = (0.0, 0.0, 0.01)


def _output(rows: list[list[float]]) -> np.ndarray:
    return np.array(rows, dtype=np.float32).T[None]  # (1, channels, anchors)


def test_two_class_slots_orientation_and_letterbox(tmp_path: Path) -> None:
    rows = [
        _row((100, 140, 40, 60), (0.9, 0.1), [(100, 115, 0.9), (100, 165, 0.8), ZERO, ZERO]),  # front
        _row((200, 160, 50, 50), (0.2, 0.8), [(5, 5, 0.02), (5, 5, 0.02), (200, 140, 0.7), (200, 180, 0.3)]),  # back
        _row((102, 141, 40, 60), (0.85, 0.1), [(0, 0, 0.9)] * 4),  # same class as the first: suppressed
        _row((100, 140, 40, 60), (0.1, 0.6), [ZERO, ZERO, (100, 115, 0.6), (100, 165, 0.6)]),  # other class: kept
        _row((250, 250, 20, 20), (0.2, 0.1), [(0, 0, 0.9)] * 4),  # below the threshold
    ]
    path = _const_onnx(tmp_path / "two.onnx", [_output(rows)], _meta())
    m = YoloPose(path, score_threshold=0.25)
    # 640x480 into 320x320: gain 0.5, 40 px of padding above and below.
    det = m.predict([np.zeros((480, 640, 3), np.uint8)])[0]
    np.testing.assert_allclose(det.scores, [0.9, 0.8, 0.6], atol=1e-6)
    assert det.back.tolist() == [False, True, True]
    np.testing.assert_allclose(det.boxes[0], [160, 140, 240, 260], atol=1e-4)
    np.testing.assert_allclose(det.kps[0], [[200, 150], [200, 250]], atol=1e-4)  # k1, k2
    np.testing.assert_allclose(det.kps[1], [[400, 200], [400, 280]], atol=1e-4)  # k3, k4
    np.testing.assert_allclose(det.kp_visible[1], [0.7, 0.3], atol=1e-6)
    np.testing.assert_allclose(det.p_back[:2], [0.1, 0.8], atol=1e-6)
    fruits = to_fruits(det)
    assert fruits[1].orientation is Orientation.back
    assert fruits[1].stem.visible and not fruits[1].navel.visible
    assert len(YoloPose(path, score_threshold=0.25, max_det=2).predict([np.zeros((480, 640, 3), np.uint8)])[0]) == 2
    assert len(YoloPose(path, score_threshold=0.95).predict([np.zeros((480, 640, 3), np.uint8)])[0]) == 0


def test_boxes_and_keypoints_are_clipped_to_the_image(tmp_path: Path) -> None:
    rows = [_row((10, 50, 40, 40), (0.9, 0.0), [(-5, 50, 0.9), (40, 400, 0.9), ZERO, ZERO])]
    m = YoloPose(_const_onnx(tmp_path / "c.onnx", [_output(rows)], _meta()))
    det = m.predict([np.zeros((320, 320, 3), np.uint8)])[0]
    np.testing.assert_allclose(det.boxes[0], [0, 30, 30, 70], atol=1e-4)
    np.testing.assert_allclose(det.kps[0], [[0, 50], [40, 320]], atol=1e-4)


def test_single_class_reads_the_surer_slot_pair(tmp_path: Path) -> None:
    rows = [
        _row((100, 100, 40, 40), (0.9,), [(100, 85, 0.9), (100, 115, 0.8), (1, 1, 0.1), (1, 1, 0.1)]),
        _row((200, 200, 40, 40), (0.7,), [(1, 1, 0.2), (1, 1, 0.1), (200, 185, 0.6), (200, 215, 0.4)]),
    ]
    path = _const_onnx(tmp_path / "one.onnx", [_output(rows)], _meta(names={0: "dragon_fruit"}))
    m = YoloPose(path)
    assert m.layout == "single-class"
    det = m.predict([np.zeros((320, 320, 3), np.uint8)])[0]
    assert det.back.tolist() == [False, True]
    np.testing.assert_allclose(det.kps[0], [[100, 85], [100, 115]], atol=1e-4)
    np.testing.assert_allclose(det.kps[1], [[200, 185], [200, 215]], atol=1e-4)
    np.testing.assert_allclose(det.p_back, [0.1 / 0.95, 0.5 / 0.65], atol=1e-5)


def test_end_to_end_export_is_read_without_nms(tmp_path: Path) -> None:
    rows = np.zeros((1, 300, 18), np.float32)
    rows[0, 0] = [10, 10, 50, 90, 0.8, 1, 0, 0, 0.1, 0, 0, 0.1, 30, 20, 0.9, 30, 80, 0.9]
    rows[0, 1] = [10, 10, 50, 90, 0.7, 0, 30, 20, 0.9, 30, 80, 0.9, 0, 0, 0.1, 0, 0, 0.1]  # overlaps: kept (no NMS)
    m = YoloPose(_const_onnx(tmp_path / "e2e.onnx", [rows], _meta(end2end=True)))
    det = m.predict([np.zeros((320, 320, 3), np.uint8)])[0]
    assert det.back.tolist() == [True, False]
    np.testing.assert_allclose(det.kps[0], [[30, 20], [30, 80]])


def test_batches_of_any_image_sizes(tmp_path: Path) -> None:
    rows = [_row((160, 160, 100, 100), (0.9, 0.1), [(160, 120, 0.9), (160, 200, 0.9), ZERO, ZERO])]
    m = YoloPose(_const_onnx(tmp_path / "c.onnx", [_output(rows)], _meta()))
    dets = m.predict([np.zeros((320, 320, 3), np.uint8), np.zeros((100, 400, 3), np.uint8)])
    np.testing.assert_allclose(dets[0].boxes[0], [110, 110, 210, 210], atol=1e-4)
    # 400x100 → gain 0.8, 320x80, 120 px of padding above: the box is clipped to the image.
    np.testing.assert_allclose(dets[1].boxes[0], [137.5, 0, 262.5, 100], atol=1e-4)


# --- bad input ---------------------------------------------------------------------------


def _refused(path: Path, *words: str, **kw: object) -> str:
    with pytest.raises(FormatError) as err:
        YoloPose(path, **kw)
    msg = str(err.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_a_file_that_is_not_a_model(tmp_path: Path) -> None:
    (tmp_path / "notes.onnx").write_text("hello")
    _refused(tmp_path / "notes.onnx", "not a readable ONNX model", "kpt_shape [4, 3]")
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 100)
    _refused(tmp_path / "junk.pt", "not an Ultralytics checkpoint")
    (tmp_path / "m.txt").write_text("x")
    _refused(tmp_path / "m.txt", "'.txt'", ".onnx")
    _refused(tmp_path / "missing.onnx", "not found")


def test_a_dfpe_checkpoint_is_not_an_ultralytics_one() -> None:
    from dfpe.model.io import DEFAULT_WEIGHTS

    assert is_ultralytics_checkpoint(PT)
    assert not is_ultralytics_checkpoint(DEFAULT_WEIGHTS)
    _refused(DEFAULT_WEIGHTS, "not an Ultralytics checkpoint")


def test_pt_without_ultralytics_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ultralytics", None)  # as in an environment without the extra
    msg = _refused(PT, "pip install 'dfpe-studio[ultralytics]'", "format=onnx")
    assert "optional extra" in msg


@pytest.mark.parametrize(
    ("meta", "channels", "words"),
    [
        (_meta(kpt_shape=(17, 3)), 4 + 2 + 51, ["kpt_shape [17, 3]"]),  # COCO person keypoints
        (_meta(), 4 + 2, ["output shape", "(batch, 18, anchors)"]),  # a detection head's output
        (_meta(task="detect"), 4 + 2, ["'detect' model"]),
        (_meta(names={0: "a", 1: "b", 2: "c"}), 4 + 3 + 12, ["3 classes"]),
        (_meta(names={0: "fruit_back", 1: "fruit_front"}), 4 + 2 + 12, ["do not fit the two-class layout"]),
        (_meta(names={0: "cat", 1: "dog"}), 4 + 2 + 12, ["do not fit"]),
        (None, 4 + 2 + 12, ["no kpt_shape"]),
    ],
)
def test_models_of_another_kind_are_refused(tmp_path: Path, meta: dict[str, object] | None, channels: int,
                                            words: list[str]) -> None:
    path = _const_onnx(tmp_path / "bad.onnx", [np.zeros((1, channels, 10), np.float32)], meta)
    _refused(path, *words)


def test_a_segmentation_model_is_refused(tmp_path: Path) -> None:
    outs = [np.zeros((1, 4 + 2 + 32, 10), np.float32), np.zeros((1, 32, 80, 80), np.float32)]
    _refused(_const_onnx(tmp_path / "seg.onnx", outs, _meta(task="segment")), "'segment' model")
    _refused(_const_onnx(tmp_path / "seg2.onnx", outs, _meta()), "2 outputs", "segmentation")


def test_a_static_export_takes_only_its_size(tmp_path: Path) -> None:
    path = _const_onnx(tmp_path / "c.onnx", [np.zeros((1, 18, 10), np.float32)], _meta())
    _refused(path, "320x320", "imgsz=640", size=640)
    assert YoloPose(path, size=320).input_shape == (320, 320)
    dyn = _const_onnx(tmp_path / "d.onnx", [np.zeros((1, 18, 10), np.float32)], _meta(), in_shape=("b", 3, "h", "w"))
    assert YoloPose(dyn, size=416).input_shape == (416, 416)
    assert YoloPose(dyn).input_shape == (320, 320)
