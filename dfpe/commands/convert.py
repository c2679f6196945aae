"""``dfpe convert``: LabelMe / YOLO pseudo four-keypoint / COCO, folder to folder."""

from __future__ import annotations

import re
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer


class Fmt(str, Enum):
    labelme = "labelme"
    yolo = "yolo"
    coco = "coco"


def convert(
    src: Annotated[Path, typer.Argument(help="Source: a LabelMe folder, a YOLO dataset folder (data.yaml) or a COCO JSON.")],
    dst: Annotated[Path, typer.Argument(help="Destination folder (or .json file for COCO).")],
    to: Annotated[Fmt, typer.Option("--to", help="Target format.", case_sensitive=False)],
    from_: Annotated[Fmt | None, typer.Option("--from", help="Source format (default: detected).",
                                              case_sensitive=False)] = None,
    val_fraction: Annotated[float, typer.Option(help="YOLO: fraction of images in the val split (by a hash of "
                                                     "the image, so stable across exports).", min=0.0, max=1.0)] = 0.2,
    single_class: Annotated[bool, typer.Option(help="YOLO: one class (dragon_fruit), orientation by slot pair; "
                                                    "COCO: one category with an orientation attribute.")] = False,
    copy_images: Annotated[bool, typer.Option(help="Copy images instead of linking (YOLO) or referencing them.")] = False,
    skip_invalid: Annotated[bool, typer.Option(help="Skip bad files and write the rest (exit 0); by default a "
                                                    "bad file fails the conversion and nothing is written.")] = False,
    root: Annotated[list[Path] | None, typer.Option(help="Extra folders imagePath / file_name may resolve into.")] = None,
    images: Annotated[Path | None, typer.Option(help="COCO source: the folder file_name is relative to "
                                                     "(default: the COCO file's folder).")] = None,
    annotator: Annotated[str, typer.Option(help="Annotator name recorded for imported labels.")] = "imported",
    trust_sizes: Annotated[bool, typer.Option(help="LabelMe: trust imageWidth/imageHeight instead of opening "
                                                   "each image header to check them (faster).")] = False,
    workers: Annotated[int | None, typer.Option(help="LabelMe: reader processes (default: one per CPU this process "
                                                     "may use, on folders of 256 files or more).", min=1)] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="List every warning (default: one line per kind, "
                                                                  "with its count).")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Convert annotations between formats; a bad file fails it all (exit 1, nothing written) unless --skip-invalid."""
    from dfpe.errors import DfpeError
    from dfpe.formats.convert import convert as run

    try:
        s = run(src, dst, to.value, from_.value if from_ else None, val_fraction=val_fraction,
                single_class=single_class, copy_images=copy_images, roots=list(root or []), images_root=images,
                annotator=annotator, progress=not quiet, trust_sizes=trust_sizes, skip_invalid=skip_invalid,
                workers=workers)
    except (DfpeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise typer.Exit(code=2) from None
    if verbose:
        for w in s.warnings:
            print(f"warning: {w}", file=sys.stderr)
    else:
        for count, example in warning_kinds(s.warnings):
            more = f" — {count:,} of this kind (--verbose lists them)" if count > 1 else ""
            print(f"warning: {example}{more}", file=sys.stderr)
    if s.skipped:
        print(f"{'skipped' if s.written else 'refused'} {len(s.skipped)} file(s):")
        for origin, reason in s.skipped:
            print(f"  {origin}: {reason}")
    else:
        print("skipped 0 files")
    if s.warnings:
        print(f"{len(s.warnings)} warning(s)")
    if not s.written:
        print(f"error: {s.failure}; nothing written to {', '.join(s.outputs)}", file=sys.stderr)
        raise typer.Exit(code=1)
    print(f"converted {s.converted} image(s), {s.fruits} fruit(s) → {', '.join(s.outputs)}")
    for n in s.notes:
        print(f"  {n}")


_NUMBER = re.compile(r"-?\d+(?:[.,]\d+)*(?:e[-+]?\d+)?")
_QUOTED = re.compile(r"'[^']*'")
#: Every ASCII digit to 0: the kind of a text is that of its zeroed copy (the patterns above
#: see digits only as digits), and warnings of one kind have few zeroed copies, so the two
#: substitutions run once per copy, not once per warning (23,250 on the bench folder).
_ZERO_DIGITS = bytes.maketrans(b"0123456789", b"0000000000")
_KIND_MEMO = 4096


def warning_kinds(warnings: list[str]) -> list[tuple[int, str]]:
    """(count, first example) per kind of warning, in order of first appearance: a warning's
    kind is its text without the file it names, numbers and quoted names (25,693 lines of
    "navel … lies in 2 boxes" on one folder become one line)."""
    kinds: dict[str, list] = {}
    memo: dict[bytes, str] = {}
    for w in warnings:
        head, sep, rest = w.partition(": ")
        text = rest if sep and ("/" in head or "\\" in head or head.endswith(".json")) else w
        zeroed = text.encode("utf-8", "surrogatepass").translate(_ZERO_DIGITS)
        key = memo.get(zeroed)
        if key is None:
            key = _QUOTED.sub("'…'", _NUMBER.sub("#", text))
            if len(memo) < _KIND_MEMO:
                memo[zeroed] = key
        entry = kinds.get(key)
        if entry is None:
            kinds[key] = [1, w]
        else:
            entry[0] += 1
    return [(n, example) for n, example in kinds.values()]


def register(app: typer.Typer) -> None:
    app.command("convert")(convert)
