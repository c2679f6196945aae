"""``sample_data/``: a small ready project made from renders, by one command.

Layout (what the app and the store open as a project)::

    images/NAME.jpg
    labels/alice/NAME.json    LabelMe 5.2.1, imagePath "../../images/NAME.jpg"
    labels/bob/NAME.json
    truth/NAME.json           ground truth (dfpe.synth.truth)
    README.md

Alice's labels are the ground-truth labels. Bob's second pass covers a few of her images
with the small noise of a second person (σ 0.7 px) and a handful of real disagreements,
chosen where they happen in practice: occluded keypoints above all, one front/back swap and
one missed fruit. A few images are left unlabelled. Usage:
``dfpe synth-sample sample_data`` (renderer v2, seed 7; or ``python -m dfpe.synth.sample
sample_data``). ``--renderer v1`` remakes the earlier sample byte for byte.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fsutil import atomic_write_bytes, atomic_write_text, make_temp_dir
from ..schema import Annotation, Box, Fruit, Keypoint, Orientation
from .dataset import encode_jpeg
from .render import SynthSample, render_sample

N_IMAGES = 24
N_LARGE = 8  #: 1920×1080 field frames; the rest are 640×640 close-ups
N_UNLABELLED = 4
N_BOB = 8
JPEG_QUALITY = 85
BOB_SIGMA_PX = 0.7
#: The seed the shipped sample is made with, for either renderer: every planned
#: disagreement finds a fruit it fits under it (another seed may not, and says so).
SEED = 7


@dataclass
class Disagreement:
    image: str
    fruit: int  #: index in alice's label file
    kind: str
    detail: str


def _with(annotation: Annotation, annotator: str, fruits: list[Fruit]) -> Annotation:
    fr = [f.model_copy(update={"annotator": annotator}) for f in fruits]
    return annotation.model_copy(update={"annotator": annotator, "fruits": fr})


def _jitter_kp(kp: Keypoint | None, box: Box, rng: np.random.Generator, w: int, h: int) -> Keypoint | None:
    if kp is None:
        return None
    x = float(np.clip(kp.x + rng.normal(0, BOB_SIGMA_PX), box.x1, box.x2))
    y = float(np.clip(kp.y + rng.normal(0, BOB_SIGMA_PX), box.y1, box.y2))
    return kp.model_copy(update={"x": round(x, 2), "y": round(y, 2)})


def _jitter(f: Fruit, rng: np.random.Generator, w: int, h: int) -> Fruit:
    b = f.box
    e = rng.normal(0, BOB_SIGMA_PX, 4)
    x1, y1 = max(0.0, b.x1 + e[0]), max(0.0, b.y1 + e[1])
    x2, y2 = min(float(w), b.x2 + e[2]), min(float(h), b.y2 + e[3])
    box = Box(x1=round(x1, 2), y1=round(y1, 2), x2=round(x2, 2), y2=round(y2, 2))
    return f.model_copy(update={"box": box, "stem": _jitter_kp(f.stem, box, rng, w, h), "navel": _jitter_kp(f.navel, box, rng, w, h)})


def _move_inside(kp: Keypoint, box: Box, dist: float, rng: np.random.Generator) -> Keypoint:
    """``kp`` moved ``dist`` px in a direction that keeps it inside ``box``."""
    for _ in range(64):
        ang = rng.uniform(0, 2 * np.pi)
        x, y = kp.x + dist * np.cos(ang), kp.y + dist * np.sin(ang)
        if box.x1 <= x <= box.x2 and box.y1 <= y <= box.y2:
            return kp.model_copy(update={"x": round(float(x), 2), "y": round(float(y), 2)})
    return kp.model_copy(update={"x": round(float(np.clip(kp.x + dist, box.x1, box.x2)), 2)})


def _bob_pass(samples: list[SynthSample], rng: np.random.Generator) -> tuple[dict[str, Annotation], list[Disagreement]]:
    """Bob's annotations of ``N_BOB`` of alice's images, with the planned disagreements."""
    # Pick images rich in occluded keypoints first (that is where annotators disagree).
    def occluded(s: SynthSample) -> int:
        return sum((not f.stem.visible) + (not f.navel.visible) for f in s.annotation.fruits if f.stem and f.navel)

    chosen = sorted(samples, key=lambda s: (-occluded(s), s.name))[:N_BOB]
    chosen.sort(key=lambda s: s.name)
    planned = ["navel_moved", "visibility_flipped", "stem_moved", "orientation_swapped", "fruit_missed", "visibility_flipped"]
    out: dict[str, Annotation] = {}
    notes: list[Disagreement] = []
    todo = list(planned)
    for s in chosen:
        w, h = s.annotation.image.width, s.annotation.image.height
        fruits = [_jitter(f, rng, w, h) for f in s.annotation.fruits]
        done_here = False
        for i, f in enumerate(list(fruits)):
            if not todo or done_here:
                break
            kind = todo[0]
            truth_f = s.annotation.fruits[i]
            if kind == "navel_moved" and not truth_f.navel.visible:
                fruits[i] = f.model_copy(update={"navel": _move_inside(truth_f.navel, f.box, 15.0, rng)})
                notes.append(Disagreement(s.name, i, kind, "occluded navel placed 15 px from alice's"))
            elif kind == "stem_moved" and not truth_f.stem.visible:
                dist = min(12.0, 0.15 * (f.box.width + f.box.height))
                fruits[i] = f.model_copy(update={"stem": _move_inside(truth_f.stem, f.box, dist, rng)})
                notes.append(Disagreement(s.name, i, kind, f"occluded stem placed {dist:.0f} px from alice's"))
            elif kind == "visibility_flipped" and (not truth_f.stem.visible or not truth_f.navel.visible):
                name = "stem" if not truth_f.stem.visible else "navel"
                kp = getattr(f, name)
                fruits[i] = f.model_copy(update={name: kp.model_copy(update={"visible": True})})
                notes.append(Disagreement(s.name, i, kind, f"{name} marked visible (alice: occluded)"))
            elif kind == "orientation_swapped" and len(fruits) >= 1:
                other = Orientation.back if f.orientation is Orientation.front else Orientation.front
                fruits[i] = f.model_copy(update={"orientation": other})
                notes.append(Disagreement(s.name, i, kind, f"{other.value} (alice: {f.orientation.value})"))
            elif kind == "fruit_missed" and len(fruits) >= 2:
                fruits[i] = None  # type: ignore[call-overload]
                notes.append(Disagreement(s.name, i, kind, "fruit not labelled by bob"))
            else:
                continue
            todo.pop(0)
            done_here = True
        out[s.name] = _with(s.annotation, "bob", [f for f in fruits if f is not None])
    if todo:
        raise RuntimeError(f"sample project: could not place the disagreements {todo} (try another seed)")
    return out, notes


def _readme(
    samples: list[SynthSample], alice: list[str], bob: dict[str, Annotation], notes: list[Disagreement], seed: int, unlabelled: list[str],
    renderer: str = "v1",
) -> str:
    big = sum(1 for s in samples if s.image.shape[1] == 1920)
    n_fruits = sum(len(s.annotation.fruits) for s in samples)
    if renderer == "v1":  # v1's README stays what it always was, byte for byte
        command = f"dfpe synth-sample sample_data --seed {seed}"
        truth_lines = [
            "- `truth/`: per image the true 3D pose of every fruit (axis, roll, yaw, m, semi-axes,",
            "  visibility, occlusion; fruits > 50 % occluded are recorded as ignored and not labelled).",
        ]
        rendered = "orthographic camera"
    else:
        command = f"dfpe synth-sample sample_data --renderer {renderer} --seed {seed}"
        stages = sorted({st for s in samples for st in (s.truth.label_stages or [])})
        n_all = sum(len(s.truth.fruits) for s in samples)
        n_unlab = sum(1 for s in samples for f in s.truth.fruits if f.unlabelled_reason)
        truth_lines = [
            "- `truth/`: per image the true 3D pose of every fruit (axis, roll, yaw, m, semi-axes,",
            "  visibility, occlusion; fruits > 50 % occluded are recorded as ignored and not labelled),",
            "  each fruit's ripeness stage, its box with the bracts (the label's) and its body-only box.",
            f"- Renderer {renderer}: {n_all} fruits are drawn, of every ripeness stage; only the mature ones",
            f"  ({', '.join(stages)}: the paper's convention) are labelled, so {n_unlab} unripe or turning fruits",
            "  are in the images without a label, as a labeller following that convention leaves them.",
        ]
        rendered = f"orthographic camera, renderer {renderer}"
    lines = [
        "# sample_data — a small ready DFPE project",
        "",
        "Synthetic orchard images rendered by `dfpe.synth` (there is no downloadable dragon-fruit",
        "data set), laid out as a project the app opens as it is. Made by one command:",
        "",
        "```bash",
        command,
        "```",
        "",
        "It is deterministic: rerunning it rewrites the same labels and truth files.",
        "",
        f"- `images/`: {len(samples)} JPEGs (quality {JPEG_QUALITY}): {len(samples) - big} close-ups at 640×640, "
        f"{big} field frames at 1920×1080; {n_fruits} labelled fruits, {rendered}.",
        f"- `labels/alice/`: LabelMe 5.2.1 files for {len(alice)} images (`imagePath` "
        "`../../images/NAME.jpg`). Alice's labels are the renderer's ground-truth labels.",
        f"- `labels/bob/`: a second annotator's pass on {len(bob)} of alice's images: his points "
        f"carry a second person's noise (σ {BOB_SIGMA_PX} px) and the disagreements below.",
        f"- {len(unlabelled)} images are not labelled by anyone yet: " + ", ".join(f"`{u}`" for u in unlabelled) + ".",
        *truth_lines,
        "",
        "No database is committed: opening the folder as a project builds it from these files.",
        "",
        "## Bob's deliberate disagreements with alice",
        "",
        "| image | fruit (alice's index) | kind | what |",
        "| --- | --- | --- | --- |",
    ]
    for n in notes:
        lines.append(f"| `{n.image}` | {n.fruit} | {n.kind} | {n.detail} |")
    lines.append("")
    return "\n".join(lines)


def ambiguous(annotation: Annotation) -> bool:
    """Whether a keypoint lies in another fruit's box too (LabelMe readers must then guess
    and warn; the sample project should open without a single warning)."""
    fruits = annotation.fruits
    for i, f in enumerate(fruits):
        for j, g in enumerate(fruits):
            if i != j and any(kp is not None and g.box.contains(kp) for kp in (f.stem, f.navel)):
                return True
    return False


def make_sample_project(out: str | Path, seed: int = SEED, progress: bool = True, renderer: str = "v2") -> str:
    """(Re)create the sample project in ``out``; returns a one-line summary."""
    from tqdm import tqdm

    from ..formats.labelme import write_labelme
    from .render import RENDERERS

    if renderer not in RENDERERS:
        raise ValueError(f"renderer = {renderer!r} is not one of {RENDERERS}")
    seed = int(seed)
    out = Path(out)
    samples: list[SynthSample] = []
    index = 0
    bar = tqdm(total=N_IMAGES, desc="sample_data", unit="img", disable=not progress)
    while len(samples) < N_IMAGES:
        # Field frames interleaved with close-ups; every image shows at least one labelled fruit.
        large = len(samples) % 3 == 2 and sum(s.image.shape[1] == 1920 for s in samples) < N_LARGE
        s = render_sample(seed, index, (1920, 1080) if large else (640, 640), renderer=renderer)
        index += 1
        if s.annotation.fruits and not ambiguous(s.annotation):
            samples.append(s)
            bar.update(1)
    bar.close()
    rng = np.random.default_rng([seed, 99])
    order = rng.permutation(N_IMAGES)
    unlabelled = sorted(samples[i].name for i in order[:N_UNLABELLED])
    labelled = [s for s in samples if s.name not in unlabelled]
    bob, notes = _bob_pass(labelled, rng)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(out.parent, f".{out.name}.")
    try:
        for sub in ("images", "labels/alice", "labels/bob", "truth"):
            (tmp / sub).mkdir(parents=True)
        for s in samples:
            atomic_write_bytes(tmp / "images" / f"{s.name}.jpg", encode_jpeg(s.image, JPEG_QUALITY), fsync=False)
            atomic_write_text(tmp / "truth" / f"{s.name}.json", s.truth.dumps(), fsync=False)
        for s in labelled:
            ann = _with(s.annotation, "alice", list(s.annotation.fruits))
            write_labelme(tmp / "labels" / "alice" / f"{s.name}.json", ann, f"../../images/{s.name}.jpg")
        for name, ann in bob.items():
            write_labelme(tmp / "labels" / "bob" / f"{name}.json", ann, f"../../images/{name}.jpg")
        atomic_write_text(tmp / "README.md", _readme(samples, [s.name for s in labelled], bob, notes, seed, unlabelled, renderer))
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            if old.exists():
                shutil.rmtree(old)
            out.rename(old)
        tmp.rename(out)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return f"{out}: {len(samples)} images, alice {len(labelled)}, bob {len(bob)} ({len(notes)} disagreements), {len(unlabelled)} unlabelled, {size / 1e6:.1f} MB"


if __name__ == "__main__":
    print(make_sample_project(sys.argv[1] if len(sys.argv) > 1 else "sample_data", int(sys.argv[2]) if len(sys.argv) > 2 else SEED))
