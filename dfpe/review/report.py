"""Write the agreement report: ``index.html`` with plots (PNG files beside it),
``summary.json``, and CSV tables (annotator pairs, matched fruit pairs, disputes by cause,
images awaiting a second pass). Every file is written atomically; ``index.html`` last.
"""

from __future__ import annotations

import csv
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from dfpe.fsutil import atomic_write_bytes, atomic_write_text

from .arrays import VISIBILITY_NAMES
from .causes import CAUSE_NAMES
from .summary import MEASURES, AgreementSummary, PairSummary

PAIR_COLUMNS = (
    "mode", "a", "b", "images", "fruits_a", "fruits_b", "matched", "only_a", "only_b", "disputed_pairs",
    "kappa_orientation", "kappa_visibility", "agreement_orientation", "agreement_visibility",
)


def _csv(rows: list[dict[str, Any]], columns: list[str] | tuple[str, ...]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r.get(k) is None else r.get(k) for k in columns})
    return buf.getvalue()


def _cause_list(s: AgreementSummary) -> list[str]:
    """Our causes in queue order, then any other cause the store holds (older tools, imports)."""
    extra = sorted((set(s.disputes["by_cause"]) | set(s.disputes["by_primary_cause"])) - set(CAUSE_NAMES))
    return list(CAUSE_NAMES) + extra


def _csv_columns(columns: dict[str, list[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns.keys())
    w.writerows(("" if v is None else v for v in row) for row in zip(*columns.values()))
    return buf.getvalue()


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def pair_figure(p: PairSummary, narrow: bool = False) -> bytes:
    """Histograms of the six measures and the two confusion matrices of one pair, as PNG;
    ``narrow``: two columns (4 × 2) sized for a side panel about 400 px wide."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if narrow:
        fig, grid = plt.subplots(4, 2, figsize=(4.6, 8.4))
        axes = np.array([grid.ravel()[:4], grid.ravel()[4:]])  # the same (2, 4) order as the wide layout
    else:
        fig, axes = plt.subplots(2, 4, figsize=(14, 6))
    for ax, (key, label, unit) in zip(axes.ravel()[:6], MEASURES):
        v = p.values.get(key, np.empty(0))
        v = v[np.isfinite(v)]
        if v.size:  # one filled step artist, not one patch per bin: drawing stays fast
            counts, edges = np.histogram(v, bins=40)
            ax.stairs(counts, edges, fill=True, color="#3a7" if key in ("iou", "oks") else "#37a")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{label}\n(n={v.size})" if narrow else f"{label} (n={v.size})", fontsize=7.5 if narrow else 9)
        if unit:
            ax.set_xlabel(unit)
    for ax, cm, names, title, kappa in (
        (axes[1, 2], p.confusion_orientation, ("front", "back"), "orientation", p.kappa_orientation),
        (axes[1, 3], p.confusion_visibility, VISIBILITY_NAMES, "visibility", p.kappa_visibility),
    ):
        m = np.asarray(cm)
        ax.imshow(m, cmap="Blues")
        for (i, j), c in np.ndenumerate(m):
            ax.text(j, i, str(c), ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(names)), names, fontsize=7)
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.set_xlabel(p.b, fontsize=8)
        ax.set_ylabel(p.a, fontsize=8)
        ax.set_title(f"{title}: κ = {'n/a' if kappa is None else f'{kappa:.3f}'}", fontsize=9)
    fig.suptitle(p.label, fontsize=10 if narrow else None)
    if narrow:
        for ax in axes.ravel():
            ax.tick_params(labelsize=7)
        for ax in axes[1, 2:]:
            ax.tick_params(axis="x", labelrotation=35)
        fig.subplots_adjust(left=0.13, right=0.97, top=0.93, bottom=0.06, hspace=0.75, wspace=0.45)
    else:
        fig.subplots_adjust(left=0.05, right=0.98, top=0.9, bottom=0.09, hspace=0.45, wspace=0.3)
    return _png(fig)


def causes_figure(s: AgreementSummary, narrow: bool = False) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = _cause_list(s)
    by = s.disputes["by_cause"]
    opened = [by.get(c, {}).get("open", 0) for c in names]
    resolved = [by.get(c, {}).get("resolved", 0) for c in names]
    fig, ax = plt.subplots(figsize=(4.6, 3.6) if narrow else (8, 3.5))
    y = np.arange(len(names))
    ax.barh(y, opened, color="#c44", label="open")
    ax.barh(y, resolved, left=opened, color="#999", label="resolved")
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("disputes (each cause a dispute carries)")
    ax.legend(fontsize=8)
    if narrow:
        ax.set_xlabel("disputes", fontsize=8)
        ax.tick_params(labelsize=7)
        fig.subplots_adjust(left=0.42, right=0.96, top=0.95, bottom=0.13)
    else:
        fig.subplots_adjust(left=0.3, right=0.97, top=0.95, bottom=0.15)
    return _png(fig)


def render_figures(s: AgreementSummary) -> dict[str, bytes]:
    """File name → PNG bytes: one figure per annotator pair, one of disputes by cause."""
    figs = {f"pair_{i}.png": pair_figure(p) for i, p in enumerate(s.pairs)}
    figs["disputes_by_cause.png"] = causes_figure(s)
    return figs


def _stat_table(p: PairSummary) -> str:
    head = "<tr><th>measure</th><th>n</th><th>mean</th><th>min</th><th>p5</th><th>median</th><th>p95</th><th>max</th></tr>"
    body = []
    for key, label, unit in MEASURES:
        st = p.stats[key]
        cells = "".join(f"<td>{'' if st[c] is None else st[c]}</td>" for c in ("n", "mean", "min", "p5", "median", "p95", "max"))
        body.append(f"<tr><td>{html.escape(label)}{' (' + unit + ')' if unit else ''}</td>{cells}</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def _yaw_table(p: PairSummary) -> str:
    head = "<tr><th>|yaw| of A</th><th>n</th><th>median |Δyaw|</th><th>p95 |Δyaw|</th><th>max</th></tr>"
    body = "".join(
        f"<tr><td>{html.escape(k)}°</td><td>{v['n']}</td><td>{'' if v['median'] is None else v['median']}</td>"
        f"<td>{'' if v['p95'] is None else v['p95']}</td><td>{'' if v['max'] is None else v['max']}</td></tr>"
        for k, v in p.dyaw_by_yaw.items()
    )
    return f"<p>Δyaw by yaw (yaw is least determined side-on, near 0°):</p><table>{head}{body}</table>"


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3f}"
    return html.escape(str(v))


def render_html(s: AgreementSummary, figures: dict[str, bytes]) -> str:
    e = html.escape
    th = ", ".join(f"{k} = {v:g}" for k, v in s.thresholds.items())
    rows = "".join(
        "<tr>" + "".join(f"<td>{_fmt(p.to_dict()[c])}</td>" for c in PAIR_COLUMNS) + "</tr>" for p in s.pairs
    )
    pair_sections = "".join(
        f"<h3>{e(p.label)}</h3>"
        f"<p>κ orientation {_fmt(p.kappa_orientation)}, κ visibility {_fmt(p.kappa_visibility)}; "
        f"{p.matched} matched fruit pairs, {p.only_a} only in {e(p.a)}, {p.only_b} only in {e(p.b)}, "
        f"{p.disputed_pairs} matched pairs disputed.</p>"
        f"{_stat_table(p)}{_yaw_table(p)}<p>Causes found: "
        + ", ".join(f"{e(k)} {v}" for k, v in p.causes.items() if v)
        + f"</p><img src='pair_{i}.png' alt='{e(p.label)}'>"
        for i, p in enumerate(s.pairs)
    )
    d = s.disputes
    cause_rows = "".join(
        f"<tr><td>{e(c)}</td><td>{d['by_cause'].get(c, {}).get('open', 0)}</td><td>{d['by_cause'].get(c, {}).get('resolved', 0)}</td>"
        f"<td>{d['by_primary_cause'].get(c, {}).get('open', 0)}</td><td>{d['by_primary_cause'].get(c, {}).get('resolved', 0)}</td></tr>"
        for c in _cause_list(s)
    )
    waiting = "".join(f"<li>{e(pth)}</li>" for pth in s.awaiting_paths)
    more = s.awaiting_second_pass - len(s.awaiting_paths)
    verdicts = ", ".join(f"{e(r)}: {v['agreed']} agreed, {v['disputed']} disputed" for r, v in s.verdicts.items()) or "none"
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Agreement report — {e(s.project)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1300px}}table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px;text-align:right}}th{{background:#eee}}
td:first-child{{text-align:left}}img{{max-width:100%}}</style></head><body>
<h1>Agreement report</h1>
<p>Project <code>{e(s.project)}</code>, generated {e(s.generated_at)}. {s.images} images,
{s.second_pass_selected} selected for a second pass, <b>{s.awaiting_second_pass} still awaiting it</b>.</p>
<p>Thresholds: {e(th)}. OKS uses σ = {', '.join(f'{x:g}' for x in s.oks_sigmas)} (stem, navel) with
annotator A's box area and labelled keypoints as the reference (pycocotools convention).
Blind pairs are independent annotations matched by Hungarian assignment on IoU; cross pairs
come from cross-verification verdicts (the reviewer saw A's work: biased towards agreement).
Δyaw is B − A over pairs of the same orientation; orientation disagreement is in its κ.
Visibility κ is over every keypoint of every matched pair, three categories (absent, occluded,
visible); κ is n/a where both annotators used a single category throughout. The causes per
pair are recomputed with the current thresholds; the dispute table counts what the store holds.</p>
<h2>Annotator pairs</h2>
<table><tr>{''.join(f'<th>{c}</th>' for c in PAIR_COLUMNS)}</tr>{rows}</table>
{pair_sections}
<h2>Disputes</h2>
<p>{d['open']} open, {d['resolved']} resolved (of which {d.get('superseded', 0)} superseded by a newer
comparison of the same pair, without consensus). Verdicts: {verdicts}.</p>
<table><tr><th>cause</th><th>open (any)</th><th>resolved (any)</th><th>open (primary)</th><th>resolved (primary)</th></tr>{cause_rows}</table>
<img src="disputes_by_cause.png" alt="disputes by cause">
<h2>Awaiting a second pass</h2>
<p>{s.awaiting_second_pass} images: {s.awaiting_second_pass - s.awaiting_comparison} labelled once, waiting for a second
person (by who labelled them: {e(', '.join(f'{k} {v}' for k, v in s.awaiting_by_annotator.items()) or 'none')}), and
{s.awaiting_comparison} labelled twice, waiting for the blind comparison (<code>dfpe review-compare</code>).
The full list is in <code>awaiting_second_pass.csv</code>.</p>
<ul>{waiting}</ul>{f'<p>… and {more} more.</p>' if more > 0 else ''}
</body></html>
"""


def write_report(s: AgreementSummary, out: str | Path, awaiting_all: list[str] | None = None) -> list[Path]:
    """Write every report file under ``out``; returns them (``index.html`` last)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def put(name: str, data: str | bytes) -> None:
        path = out / name
        (atomic_write_bytes if isinstance(data, bytes) else atomic_write_text)(path, data)  # type: ignore[operator]
        written.append(path)

    figures = render_figures(s)
    for name, png in figures.items():
        put(name, png)
    put("summary.json", s.to_json())
    put("annotator_pairs.csv", _csv([p.to_dict() for p in s.pairs], PAIR_COLUMNS))
    put("fruit_pairs.csv", _csv_columns(s.columns))
    cause_rows = [
        {"cause": c, "open": s.disputes["by_cause"].get(c, {}).get("open", 0),
         "resolved": s.disputes["by_cause"].get(c, {}).get("resolved", 0),
         "open_primary": s.disputes["by_primary_cause"].get(c, {}).get("open", 0),
         "resolved_primary": s.disputes["by_primary_cause"].get(c, {}).get("resolved", 0)}
        for c in _cause_list(s)
    ]
    put("disputes_by_cause.csv", _csv(cause_rows, ("cause", "open", "resolved", "open_primary", "resolved_primary")))
    waiting = awaiting_all if awaiting_all is not None else s.awaiting_paths
    put("awaiting_second_pass.csv", _csv_columns({"path": list(waiting)}))
    put("index.html", render_html(s, figures))
    return written


def figure_arrays(s: AgreementSummary, narrow: bool = False) -> dict[str, np.ndarray]:
    """The report's figures as RGB arrays, keyed by a caption (each pair's label, e.g.
    "alice vs bob (cross)", then "disputes by cause"); ``narrow`` for a side panel (the app)."""
    from PIL import Image

    def rgb(png: bytes) -> np.ndarray:
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    out = {p.label: rgb(pair_figure(p, narrow=narrow)) for p in s.pairs}
    out["disputes by cause"] = rgb(causes_figure(s, narrow=narrow))
    return out
