"""Tables and the plot of the evaluation protocols, in the forms of the paper's Tables 1–4.

Every function here reads the JSON report the protocols write (``coco.CocoReport.to_json()``,
``partimagenet.PartReport.to_json()``), so tables can be regenerated from a saved ``report.json``
without rerunning anything. Accuracies are fractions in the reports and percentages here.

The plot is drawn with OpenCV (a core dependency): matplotlib is not needed.
"""

from __future__ import annotations

import json
import os
import uuid
from typing import Sequence

import numpy as np

from vimex_jax.errors import InputError


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON through a temporary file and a rename."""
    path = os.fspath(path)
    tmp = f"{path}.tmp-{uuid.uuid4().hex}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, allow_nan=False)
    os.replace(tmp, path)


def write_text(path: str | os.PathLike, text: str) -> None:
    path = os.fspath(path)
    tmp = f"{path}.tmp-{uuid.uuid4().hex}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub Markdown table; the first column is left-aligned, the others right-aligned."""
    if any(len(r) != len(header) for r in rows):
        raise InputError("every table row must have as many cells as the header")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def mean_std(entry: dict | None) -> str:
    """``"73.6 ± 8.3"`` (percent) from ``{"mean": ..., "std": ...}``; ``"–"`` when not run."""
    if entry is None:
        return "–"
    return f"{100 * entry['mean']:.1f} ± {100 * entry['std']:.1f}"


def percent(rate: float | None) -> str:
    """``"% 82"`` as in the paper's Table 4; ``"–"`` when not run."""
    return "–" if rate is None else f"% {100 * rate:.0f}"


# -- COCO (Tables 1 and 3) ---------------------------------------------------------------------


def _coco_cell(cat: dict, n: int, rule: str) -> dict | None:
    res = cat["results"].get(str(n))
    return None if res is None else res[rule]


def hardest_easiest(report: dict) -> tuple[dict | None, dict | None]:
    """The categories of lowest and highest any-top-K accuracy averaged over their Ns."""
    scored = []
    for cat in report["categories"]:
        vals = [r["any_top_k"]["mean"] for r in cat["results"].values()]
        if vals:
            scored.append((float(np.mean(vals)), cat["name"], cat))
    if not scored:
        return None, None
    scored.sort(key=lambda t: (t[0], t[1]))
    return scored[0][2], scored[-1][2]


def coco_table1(report: dict) -> str:
    """Table 1's form: rows N; Any Top-K and K-NN, each Average / hardest / easiest category."""
    hard, easy = hardest_easiest(report)
    names = [f"{role} ({c['name'] if c else '–'})" for role, c in (("hardest", hard), ("easiest", easy))]
    header = ["N"] + [f"{rule} {col}" for rule in ("Any Top-K", "K-NN") for col in ["Average"] + names]
    rows = []
    for n in report["config"]["ns"]:
        avg = report["average"].get(str(n))
        row = [f"N={n}"]
        for rule in ("any_top_k", "knn"):
            row.append(mean_std(avg[rule] if avg else None))
            for cat in (hard, easy):
                row.append(mean_std(_coco_cell(cat, n, rule)) if cat else "–")
        rows.append(row)
    return markdown_table(header, rows)


def coco_table3(report: dict, rule: str = "any_top_k") -> str:
    """Table 3's form: one row per category, one column per N, ``mean ± std`` in percent."""
    ns = report["config"]["ns"]
    rows = [[c["name"]] + [mean_std(_coco_cell(c, n, rule)) for n in ns] for c in report["categories"]]
    return markdown_table(["category"] + [f"N={n}" for n in ns], rows)


def coco_markdown(report: dict) -> str:
    cfg = report["config"]
    k = "cross-validated K" if cfg["cross_validate"] else f"K={cfg['k']}"
    return (
        f"# COCO object recognition ({report['dataset']['instances']} instances, "
        f"{len(report['categories'])} categories, {cfg['draws']} draws)\n\n"
        f"## Table 1: any-top-K ({k}) vs K-NN (K={cfg['knn_k']}, majority vote)\n\n"
        + coco_table1(report)
        + f"\n## Table 3: any-top-K ({k}) per category\n\n"
        + coco_table3(report, "any_top_k")
        + f"\n## K-NN (K={cfg['knn_k']}) per category\n\n"
        + coco_table3(report, "knn")
        + "\nAccuracy on a balanced test set (as many held-out negatives as held-out positives), "
        "mean ± standard deviation over the draws of the N exemplars; see `report.json`.\n"
    )


# -- PartImageNet (Tables 2 and 4) -------------------------------------------------------------


def _setting_name(s: dict) -> str:
    return f"N={s['n']}, S={s['stride']}"


def part_table2(report: dict, supercategory: str | None = None) -> str:
    """Table 2's form: rows (N, stride); columns Average and the parts of one supercategory
    (``supercategory``, default the first one in the annotation file)."""
    parts = report["parts"]
    supers = [p["supercategory"] for p in parts]
    sup = supercategory if supercategory is not None else (supers[0] if supers else None)
    shown = [p for p in parts if p["supercategory"] == sup]
    header = ["setting", "Average"] + [p["name"] for p in shown]
    rows = []
    for key, setting in report["settings"].items():
        avg = setting["average"]
        row = [_setting_name(setting), "–" if avg is None else f"{100 * avg:.1f}"]
        row += [("–" if p["results"].get(key) is None else f"{100 * p['results'][key]['success_rate']:.1f}")
                for p in shown]
        rows.append(row)
    return markdown_table(header, rows)


def part_table4(report: dict) -> str:
    """Table 4's form: one row per part category, one column per (N, stride), ``% 82``."""
    keys = list(report["settings"])
    header = ["part"] + [_setting_name(report["settings"][k]) for k in keys]
    rows = []
    for p in report["parts"]:
        row = [p["name"]]
        for k in keys:
            r = p["results"].get(k)
            row.append(percent(None if r is None else r["success_rate"]))
        rows.append(row)
    return markdown_table(header, rows)


def part_markdown(report: dict) -> str:
    cfg = report["config"]
    return (
        f"# PartImageNet part localization ({report['dataset']['images']} images, "
        f"{len(report['parts'])} part categories, {cfg['trials']} trials)\n\n"
        "## Table 2: success rate (%)\n\n"
        + part_table2(report)
        + "\n## Table 4: success rate per part category\n\n"
        + part_table4(report)
        + "\nA trial succeeds when the arg-max of p[A(p) = A_part] over the target image's patch "
        "grid (patch centre mapped to image pixels) lies inside the target's part mask.\n"
    )


# -- the plot ----------------------------------------------------------------------------------

_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def plot_accuracy(report: dict, path: str | os.PathLike, rule: str = "any_top_k",
                  size: tuple[int, int] = (900, 600)) -> None:
    """PNG of accuracy (%) against N (log axis) per category, with ±1 std error bars.

    Drawn with OpenCV; categories beyond ten colours reuse colours with a dashed look
    (every other segment). Raises InputError when the report has no results.
    """
    import cv2

    ns = [int(n) for n in report["config"]["ns"]]
    cats = [c for c in report["categories"] if c["results"]]
    if not cats:
        raise InputError("no category has results to plot")
    w, h = size
    left, right, top, bottom = 70, 220, 40, 60
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = left, w - right, top, h - bottom
    lo, hi = np.log(min(ns)), np.log(max(ns))
    span = hi - lo if hi > lo else 1.0

    def px(n, acc):
        x = x0 + (np.log(n) - lo) / span * (x1 - x0) if hi > lo else (x0 + x1) / 2
        return int(round(x)), int(round(y1 - acc * (y1 - y0)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for acc in np.linspace(0, 1, 6):
        _, y = px(ns[0], acc)
        cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
        cv2.putText(img, f"{100 * acc:.0f}", (x0 - 40, y + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for n in ns:
        x, _ = px(n, 0)
        cv2.line(img, (x, y1), (x, y1 + 5), (0, 0, 0), 1)
        cv2.putText(img, str(n), (x - 8, y1 + 22), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    cv2.putText(img, "N (exemplars)", ((x0 + x1) // 2 - 50, h - 15), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    title = "accuracy (%) vs N, " + ("any-top-K" if rule == "any_top_k" else "K-NN")
    cv2.putText(img, title, (x0, 25), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for i, cat in enumerate(cats):
        rgb = _COLOURS[i % len(_COLOURS)]
        colour = (rgb[2], rgb[1], rgb[0])
        pts = [(n, cat["results"][str(n)][rule]) for n in ns if str(n) in cat["results"]]
        xy = [px(n, r["mean"]) for n, r in pts]
        for j, ((n, r), p) in enumerate(zip(pts, xy)):
            ylo, yhi = px(n, max(0.0, r["mean"] - r["std"]))[1], px(n, min(1.0, r["mean"] + r["std"]))[1]
            cv2.line(img, (p[0], ylo), (p[0], yhi), colour, 1)
            cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
            if j and (i < len(_COLOURS) or j % 2):
                cv2.line(img, xy[j - 1], p, colour, 2, cv2.LINE_AA)
        ly = y0 + 12 + 18 * i
        if ly < h - 10:
            cv2.line(img, (x1 + 15, ly - 4), (x1 + 35, ly - 4), colour, 2)
            cv2.putText(img, cat["name"][:22], (x1 + 40, ly), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(os.fspath(path), img):
        raise InputError(f"could not write the plot to {os.fspath(path)!r}")
