"""Collect the runs of a Hydra sweep and draw the paper's Fig. 5-style curves.

    python tools/plot_sweep.py SWEEP_DIR [--out DIR] [--max-cm 15]
    python tools/plot_sweep.py RUN_DIR --scalars        # TensorBoard scalars as a PNG

Every run folder under SWEEP_DIR that holds a `metrics.json` (written by
`python -m cascade_torch.train`) is one setting; its label is made of the
overrides (from `.hydra/overrides.yaml`) whose values differ between the runs.
Writes into `--out` (default SWEEP_DIR):

- `accuracy.png`: the fraction of test frames whose mean per-joint error is
  under D, against D (cm), one curve per setting (Fig. 5a, b, d);
- `stages.png`: the validation mean joint error after every stage, one curve
  per setting (Fig. 5c);
- `sweep.csv`: one row per run: the varying overrides, the test metrics and
  the training time.

`--scalars` instead reads the TensorBoard event files under RUN_DIR and draws
every scalar tag into `scalars.png` (a picture of what TensorBoard shows).
Drawing uses OpenCV only (matplotlib is not a dependency of the project).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

# Matplotlib's "tab10" colours as BGR, so curves look the way people expect.
_PALETTE = [
    (180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
    (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23),
]
_FONT = cv2.FONT_HERSHEY_SIMPLEX

Curve = Tuple[str, Sequence[float], Sequence[float]]


def _nice_step(span: float, target: int = 8) -> float:
    """A 1-2-5 tick step that cuts `span` into about `target` intervals."""
    if span <= 0 or not math.isfinite(span):
        return 1.0
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def _fmt(v: float, step: float = 1.0) -> str:
    """A tick label with as many decimals as the tick step needs."""
    decimals = max(0, -int(math.floor(math.log10(step)))) if step > 0 else 3
    return f"{v:.{decimals}f}"


def _canvas(size: Tuple[int, int], bottom: int) -> Tuple[np.ndarray, int, int, int, int]:
    """A white picture and its plot area: (img, left, top, plot width, plot height)."""
    w, h = size
    left, right, top = 80, 24, 48
    return np.full((h, w, 3), 255, np.uint8), left, top, w - left - right, h - top - bottom


def _draw_ylabel(img: np.ndarray, ylabel: str, top: int, ph: int) -> None:
    """A vertical y-axis label at the left edge, centred on the plot's height `ph`."""
    # OpenCV draws text horizontally only: draw it on a strip and rotate the strip.
    (tw, th), _ = cv2.getTextSize(ylabel, _FONT, 0.5, 1)
    strip = np.full((th + 10, tw + 10, 3), 255, np.uint8)
    cv2.putText(strip, ylabel, (5, th + 3), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    sy = max(0, top + (ph - strip.shape[0]) // 2)
    img[sy:sy + strip.shape[0], 8:8 + strip.shape[1]] = strip[: img.shape[0] - sy]


def _draw_legend(img: np.ndarray, entries: Sequence[Tuple[str, int, str]], left: int, top: int, pw: int,
                 right_side: bool = False) -> None:
    """A boxed legend in a top corner of the plot area.

    Args:
        entries: (label, palette index, swatch): swatch "line", "box" or "dashed".
        left, top, pw: the plot area's left and top edges and width (pixels).
    """
    if not entries:
        return
    widths = [cv2.getTextSize(lab, _FONT, 0.45, 1)[0][0] for lab, _, _ in entries]
    lw, lh = max(widths) + 50, 20 * len(entries) + 10
    lx, ly = (left + pw - lw - 10 if right_side else left + 10), top + 10
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), (255, 255, 255), -1)
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), (160, 160, 160), 1)
    for i, (label, k, swatch) in enumerate(entries):
        yy = ly + 18 + 20 * i
        colour = _PALETTE[k % len(_PALETTE)]
        if swatch == "dashed":
            for x in (lx + 8, lx + 24):
                cv2.line(img, (x, yy - 4), (x + 9, yy - 4), colour, 2, cv2.LINE_AA)
        elif swatch == "box":
            cv2.rectangle(img, (lx + 8, yy - 10), (lx + 34, yy), colour, -1)
        else:
            cv2.line(img, (lx + 8, yy - 4), (lx + 34, yy - 4), colour, 2, cv2.LINE_AA)
        cv2.putText(img, label, (lx + 40, yy), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def draw_curves(
    curves: Sequence[Curve],
    title: str,
    xlabel: str,
    ylabel: str,
    x_range: Optional[Tuple[float, float]] = None,
    y_range: Optional[Tuple[float, float]] = None,
    size: Tuple[int, int] = (960, 600),
    markers: bool = False,
    legend: str = "top-left",
    points: Sequence[Tuple[int, Sequence[float], Sequence[float]]] = (),
    note: str = "",
) -> np.ndarray:
    """Draw line curves with axes, ticks, grid and a legend.

    Args:
        curves: (label, xs, ys) per curve.
        x_range, y_range: axis limits; None = the data's range (with a margin for y).
        size: (width, height) of the picture in pixels.
        legend: "top-left" or "top-right" corner of the plot area.
        points: (curve index, xs, ys): reference points (e.g. a paper's quoted values)
            drawn as hollow squares in that curve's colour, without lines.
        note: one line of text under the title (e.g. what the squares are).

    Returns:
        (H, W, 3) uint8 BGR image.
    """
    w, h = size
    img, left, top, pw, ph = _canvas(size, bottom=64)
    xs_all = [float(x) for _, xs, _ in curves for x in xs if math.isfinite(float(x))]
    ys_all = [float(y) for _, _, ys in curves for y in ys if math.isfinite(float(y))]
    if x_range is None:
        x_range = (min(xs_all, default=0.0), max(xs_all, default=1.0))
    if y_range is None:
        lo, hi = min(ys_all, default=0.0), max(ys_all, default=1.0)
        pad = 0.05 * (hi - lo) if hi > lo else 0.5
        y_range = (lo - pad, hi + pad)
    x0, x1 = x_range
    y0, y1 = y_range
    if x1 <= x0:
        x1 = x0 + 1.0
    if y1 <= y0:
        y1 = y0 + 1.0

    def px(x: float, y: float) -> Tuple[int, int]:
        return (int(round(left + (x - x0) / (x1 - x0) * pw)), int(round(top + (1 - (y - y0) / (y1 - y0)) * ph)))

    # Grid and ticks.
    for axis, (a0, a1) in (("x", (x0, x1)), ("y", (y0, y1))):
        step = _nice_step(a1 - a0)
        t = math.ceil(a0 / step) * step
        while t <= a1 + 1e-9:
            if axis == "x":
                p, q = px(t, y0), px(t, y1)
                cv2.line(img, p, q, (230, 230, 230), 1)
                cv2.putText(img, _fmt(t, step), (p[0] - 8, p[1] + 20), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
            else:
                p, q = px(x0, t), px(x1, t)
                cv2.line(img, p, q, (230, 230, 230), 1)
                label = _fmt(t, step)
                (tw, _), _ = cv2.getTextSize(label, _FONT, 0.45, 1)
                cv2.putText(img, label, (p[0] - tw - 8, p[1] + 5), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
            t += step
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    cv2.putText(img, title, (left, 24 if note else 30), _FONT, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    if note:
        cv2.putText(img, note, (left, 42), _FONT, 0.42, (90, 90, 90), 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(xlabel, _FONT, 0.5, 1)
    cv2.putText(img, xlabel, (left + (pw - tw) // 2, h - 18), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    _draw_ylabel(img, ylabel, top, ph)

    # Curves, clipped to the plot area.
    plot = img[top:top + ph + 1, left:left + pw + 1].copy()
    for i, (label, xs, ys) in enumerate(curves):
        colour = _PALETTE[i % len(_PALETTE)]
        pts = [px(float(x), float(y)) for x, y in zip(xs, ys) if math.isfinite(float(x)) and math.isfinite(float(y))]
        pts = [(p[0] - left, p[1] - top) for p in pts]
        if len(pts) >= 2:
            cv2.polylines(plot, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        if markers or len(pts) == 1:
            for p in pts:
                cv2.circle(plot, p, 4, colour, -1, cv2.LINE_AA)
    for i, xs, ys in points:
        colour = _PALETTE[i % len(_PALETTE)]
        for x, y in zip(xs, ys):
            if math.isfinite(float(x)) and math.isfinite(float(y)):
                q = px(float(x), float(y))
                q = (q[0] - left, q[1] - top)
                cv2.rectangle(plot, (q[0] - 6, q[1] - 6), (q[0] + 6, q[1] + 6), colour, 2, cv2.LINE_AA)
    img[top:top + ph + 1, left:left + pw + 1] = plot
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)

    # Legend in the top-left corner of the plot.
    _draw_legend(img, [(lab, i, "line") for i, (lab, _, _) in enumerate(curves)], left, top, pw,
                 right_side=legend == "top-right")
    return img


# ----------------------------------------------------------------------------- sweeps
def _read_overrides(run: Path, metrics: Dict) -> List[str]:
    f = run / ".hydra" / "overrides.yaml"
    if f.is_file():
        try:
            from omegaconf import OmegaConf

            return [str(o) for o in OmegaConf.to_container(OmegaConf.load(f))]
        except Exception:  # noqa: BLE001 - fall back to what train recorded
            pass
    return [str(o) for o in metrics.get("overrides", [])]


def _split(override: str) -> Tuple[str, str]:
    key, _, value = override.lstrip("+~").partition("=")
    return key, value


def draw_bars(
    groups: Sequence[str],
    series: Sequence[Tuple[str, Sequence[float]]],
    title: str,
    ylabel: str,
    hlines: Sequence[Tuple[int, float, str]] = (),
    size: Tuple[int, int] = (1400, 620),
) -> np.ndarray:
    """Draw a grouped bar chart (one group per x label, one bar per series).

    Args:
        groups: x labels, G of them (drawn rotated under the axis).
        series: (label, G values) per series; non-finite values leave a gap.
        hlines: (series index, y, label): dashed horizontal reference lines in that
            series' colour (e.g. a paper's mean), named in the legend.
        size: (width, height) of the picture in pixels.

    Returns:
        (H, W, 3) uint8 BGR image.
    """
    w, bottom = size[0], 110  # room for the rotated group labels
    img, left, top, pw, ph = _canvas(size, bottom)
    vals = [float(v) for _, vs in series for v in vs if math.isfinite(float(v))]
    vals += [float(y) for _, y, _ in hlines]
    y1 = max(vals, default=1.0) * 1.08 or 1.0

    def py(y: float) -> int:
        return int(round(top + (1 - y / y1) * ph))

    step = _nice_step(y1)
    t = 0.0
    while t <= y1 + 1e-9:
        cv2.line(img, (left, py(t)), (left + pw, py(t)), (230, 230, 230), 1)
        label = _fmt(t, step)
        (tw, _), _ = cv2.getTextSize(label, _FONT, 0.45, 1)
        cv2.putText(img, label, (left - tw - 8, py(t) + 5), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
        t += step
    cv2.putText(img, title, (left, 30), _FONT, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    _draw_ylabel(img, ylabel, top, ph)
    n, k = max(len(groups), 1), max(len(series), 1)
    gw = pw / n
    bw = max(1, int(gw * 0.8 / k))
    for g, name in enumerate(groups):
        gx = left + g * gw + gw * 0.1
        for s, (_, vs) in enumerate(series):
            v = float(vs[g]) if g < len(vs) else float("nan")
            if math.isfinite(v):
                x = int(round(gx + s * bw))
                cv2.rectangle(img, (x, py(v)), (x + bw - 1, py(0.0)), _PALETTE[s % len(_PALETTE)], -1)
        (tw, th), _ = cv2.getTextSize(name, _FONT, 0.42, 1)
        strip = np.full((th + 8, tw + 8, 3), 255, np.uint8)
        cv2.putText(strip, name, (4, th + 2), _FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)[: bottom - 8]
        cx = int(round(left + (g + 0.5) * gw - strip.shape[1] / 2))
        if 0 <= cx and cx + strip.shape[1] <= w:
            img[top + ph + 4:top + ph + 4 + strip.shape[0], cx:cx + strip.shape[1]] = strip
    for s, y, _ in hlines:
        colour = _PALETTE[s % len(_PALETTE)]
        for x in range(left, left + pw, 16):
            cv2.line(img, (x, py(y)), (min(x + 9, left + pw), py(y)), colour, 2, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    _draw_legend(img, [(lab, s, "box") for s, (lab, _) in enumerate(series)]
                 + [(lab, s, "dashed") for s, _, lab in hlines], left, top, pw)
    return img


def collect_runs(sweep_dir: Path) -> List[Dict]:
    """Every run under `sweep_dir`: its folder, metrics and overrides (key -> value)."""
    runs = []
    for m in sorted(sweep_dir.rglob("metrics.json")):
        try:
            metrics = json.loads(m.read_text())
        except (OSError, json.JSONDecodeError) as e:
            print(f"skipping {m}: {e}", file=sys.stderr)
            continue
        ov = dict(_split(o) for o in _read_overrides(m.parent, metrics))
        ov.pop("hydra.run.dir", None)
        runs.append({"dir": m.parent, "metrics": metrics, "overrides": ov})
    return runs


def _sort_key(value: str):
    try:
        return (0, float(value), value)
    except ValueError:
        return (1, 0.0, value)


def varying_keys(runs: Sequence[Dict]) -> List[str]:
    """Override keys whose value is not the same in every run."""
    keys = sorted({k for r in runs for k in r["overrides"]})
    return [k for k in keys if len({r["overrides"].get(k) for r in runs}) > 1]


def _test(metrics: Dict) -> Dict:
    t = metrics.get("test", metrics)
    return t if isinstance(t, dict) else metrics


def accuracy_curve_of(metrics: Dict) -> Optional[Tuple[List[float], List[float]]]:
    """(thresholds_cm, fraction of frames under each) of a run's test split."""
    t = _test(metrics)
    curve = t.get("accuracy_curve") or metrics.get("accuracy_curve")
    if isinstance(curve, dict) and "thresholds_cm" in curve:
        return list(map(float, curve["thresholds_cm"])), list(map(float, curve["fraction"]))
    per_frame = t.get("per_frame_error_cm")
    if per_frame:
        err = np.asarray(per_frame, np.float64)
        th = np.linspace(0.0, 15.0, 61)
        return th.tolist(), [(err <= d).mean().item() for d in th]
    return None


def label_of(run: Dict, keys: Sequence[str]) -> str:
    if not keys:
        return run["dir"].name
    return ", ".join(f"{k.split('.')[-1].split('/')[-1]}={run['overrides'].get(k, '-')}" for k in keys)


def plot_sweep(sweep_dir: Path, out_dir: Optional[Path] = None, max_cm: float = 15.0) -> Dict[str, Path]:
    """Write accuracy.png, stages.png and sweep.csv for the runs under `sweep_dir`.

    Returns:
        name -> written path.

    Raises:
        FileNotFoundError: no run under `sweep_dir` has a metrics.json.
    """
    sweep_dir = Path(sweep_dir)
    out_dir = Path(out_dir) if out_dir is not None else sweep_dir
    runs = collect_runs(sweep_dir)
    if not runs:
        raise FileNotFoundError(f"no metrics.json under {sweep_dir}")
    keys = varying_keys(runs)
    runs.sort(key=lambda r: tuple(_sort_key(r["overrides"].get(k, "")) for k in keys))
    out_dir.mkdir(parents=True, exist_ok=True)
    written: Dict[str, Path] = {}

    curves: List[Curve] = []
    for r in runs:
        c = accuracy_curve_of(r["metrics"])
        if c is not None:
            curves.append((label_of(r, keys), [x for x in c[0] if x <= max_cm], c[1][: sum(x <= max_cm for x in c[0])]))
    if curves:
        img = draw_curves(curves, f"accuracy on the test split: {sweep_dir.name}",
                          "D: mean per-joint error threshold (cm)", "fraction of frames under D",
                          x_range=(0.0, max_cm), y_range=(0.0, 1.0))
        written["accuracy"] = out_dir / "accuracy.png"
        cv2.imwrite(str(written["accuracy"]), img)

    stage_curves: List[Curve] = []
    for r in runs:
        hist = r["metrics"].get("history", [])
        ys = [h.get("val_error_cm", h.get("train_error_cm")) for h in hist]
        pts = [(i + 1, y) for i, y in enumerate(ys) if isinstance(y, (int, float))]
        if pts:
            stage_curves.append((label_of(r, keys), [p[0] for p in pts], [p[1] for p in pts]))
    if stage_curves:
        img = draw_curves(stage_curves, "validation mean joint error after each stage",
                          "stage", "mean joint error (cm)", markers=True, legend="top-right")
        written["stages"] = out_dir / "stages.png"
        cv2.imwrite(str(written["stages"]), img)

    fields = ["run"] + keys + ["mean_joint_error_cm", "frac_under_4cm", "frac_under_6cm",
                               "bone_length_error_cm", "n_frames", "protocol", "train_time_s"]
    written["csv"] = out_dir / "sweep.csv"
    with open(written["csv"], "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(fields)
        for r in runs:
            t = _test(r["metrics"])
            row = [str(r["dir"].relative_to(sweep_dir)) if r["dir"] != sweep_dir else "."]
            row += [r["overrides"].get(k, "") for k in keys]
            row += [t.get(k, "") for k in fields[len(keys) + 1:-2]]
            row += [r["metrics"].get("protocol", ""), r["metrics"].get("train_time_s", "")]
            wr.writerow(row)
    return written


# -------------------------------------------------------------------------- scalars
def read_scalars(run_dir: Path) -> Dict[str, List[Tuple[int, float]]]:
    """tag -> [(step, value)] from every TensorBoard event file under `run_dir`."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: Dict[str, Dict[int, float]] = {}
    for d in sorted({p.parent for p in Path(run_dir).rglob("events.out.tfevents*")}):
        acc = EventAccumulator(str(d), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            for ev in acc.Scalars(tag):
                out.setdefault(tag, {})[ev.step] = ev.value
    return {k: sorted(v.items()) for k, v in out.items()}


def plot_scalars(run_dir: Path, out: Optional[Path] = None) -> Path:
    """Draw the run's scalars (one panel per tag prefix) into one PNG; returns its path."""
    run_dir = Path(run_dir)
    scalars = read_scalars(run_dir)
    if not scalars:
        raise FileNotFoundError(f"no TensorBoard scalars under {run_dir}")
    panels: Dict[str, List[Curve]] = {}
    for tag, pts in scalars.items():
        if len(pts) < 2 or tag.startswith("hparams/"):
            continue
        head, _, tail = tag.rpartition("/")
        # Families (a/b/<group>) share a panel, as do timings; every other series gets its own.
        if head.count("/") >= 1:
            panel, name = head, tail
        elif tail.startswith("time_"):
            panel, name = f"{head}/time (s)", tail[5:-2] if tail.endswith("_s") else tail[5:]
        else:
            panel, name = tag, tail or tag
        panels.setdefault(panel, []).append((name, [p[0] for p in pts], [p[1] for p in pts]))
    tiles = [draw_curves(c, name, "stage", "", size=(640, 400), markers=True, legend="top-right")
             for name, c in sorted(panels.items())]
    cols = 3
    blank = np.full_like(tiles[0], 255)
    while len(tiles) % cols:
        tiles.append(blank)
    grid = np.vstack([np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)])
    out = Path(out) if out is not None else run_dir / "scalars.png"
    cv2.imwrite(str(out), grid)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path, help="a sweep folder (or, with --scalars, a run folder)")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: the input folder)")
    ap.add_argument("--max-cm", type=float, default=15.0, help="largest threshold D on the x axis")
    ap.add_argument("--scalars", action="store_true", help="draw the TensorBoard scalars of a run instead")
    args = ap.parse_args(argv)
    if not args.dir.is_dir():
        print(f"{args.dir} is not a folder", file=sys.stderr)
        return 2
    try:
        if args.scalars:
            out = args.out / "scalars.png" if args.out else None
            if args.out:
                args.out.mkdir(parents=True, exist_ok=True)
            print(plot_scalars(args.dir, out))
        else:
            for name, path in plot_sweep(args.dir, args.out, args.max_cm).items():
                print(f"{name}: {path}")
    except FileNotFoundError as e:
        print(str(e), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
