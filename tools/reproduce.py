"""Reproduce the paper's experiments and set them beside its figures, from one command.

    python tools/reproduce.py [scale=smoke|machine|paper] [out=DIR] [doc=PATH] [jobs=N]
        [data=auto|mocap|procedural] [seed=0] [bench_seconds=S]

Runs, under `out` (default `outputs/reproduce/<scale>`), every training run the report
needs (`python -m cascade_torch.train`, one folder each in `out/runs/`), the Kinect-like
body-part baseline (`tools/eval_baselines.py`), the one-frame and batched timings of the
exported models (`python -m cascade_torch.bench`), then writes the report `doc` (default
`out/reproduction.md`) with its pictures (PNG) and every number (CSV) in the folder
`reproduction/` beside it:

- Fig. 5 a-d: accuracy curves for tree depth, trees per stage, stage counts (validation
  error after every stage) and maximum probe offset, with the paper's quoted points;
- Fig. 8: per-joint RMSE of the kinematic cascade, the joint-position cascade (Sun et al.
  2015) and the Kinect-like body-part baseline, with the paper's means;
- §5.2: the objectives in one table (the headline and the joint-position models also with
  back-fitting); Table 1: frames per second on the fast runtime;
- both protocols (whole clips held out, the paper's random frames) for the headline model.

Finished runs are reused (a run folder whose `metrics.json` says `finished`, made with the
same overrides); a killed run continues from its last stage checkpoint; so the command is
resumable: run it again. Scales: `smoke` (minutes; what the tests and CI run), `machine`
(what a 2-core machine does in about an hour: all shared motion capture, one view, smaller
forests and stage counts than the paper's), `paper` (the paper's 200 K frames, 16 trees of
depth 15, 5/10/5 stages: for a bigger machine). `data=auto` uses the shared motion capture
where it is found (`$CASCADE_MOCAP_DIR` or `../shared/data`) and the embedded procedural
motion otherwise, and the report says which.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))
from plot_sweep import accuracy_curve_of, draw_bars, draw_curves  # noqa: E402

from tqdm.auto import tqdm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# The paper's quoted values (§5.1 text, Fig. 5; §5.3, Fig. 8; Table 1): fractions of test
# frames whose mean joint error is under 4 cm and 6 cm.
PAPER_POINTS: Dict[str, Dict[str, Tuple[float, float]]] = {
    "depth": {"10": (0.40, 0.70), "15": (0.60, 0.80), "20": (0.50, 0.80)},
    "trees": {"1": (0.10, 0.35), "8": (0.25, 0.55), "16": (0.35, 0.70), "24": (0.55, 0.85)},
    "probe": {"0.1": (0.55, 0.85)},
}
PAPER_BEST = {"depth": "15", "trees": "24", "stages": "s5_10_5", "probe": "0.1"}
PAPER_MEAN_CM = {"kinematic": 2.44, "joint_position": 5.53, "body_parts": 7.62}
PAPER_FPS = {"kinematic": "100 (one CPU thread)", "joint_position": "120 (one CPU thread)",
             "body_parts": "30 (Kinect v2.0, GPU)"}

# Fig. 5's four panels: the swept override and its values, per scale below.
PANELS = {
    "depth": ("learner.max_depth", "a", "tree depth"),
    "trees": ("learner.n_trees", "b", "trees per stage"),
    "stages": ("model/stages", "c", "stages (root / torso / per limb)"),
    "probe": ("model.cascade.probe_radius", "d", "maximum probe offset (m)"),
}

# The headline model: the package's best kinematic cascade (README, "Accuracy levers").
HEADLINE = ("model.cascade.objective=euler", "model.cascade.body_stages=2")
BACKFIT = "trainer.callbacks.backfit.enabled=true"
# §5.2: name -> (what it computes, overrides replacing HEADLINE).
OBJECTIVES: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    "pose_gradient_eq3": ("Eq. 3 verbatim: raw pose gradient, one step size per stage, raw units",
                          ("model.cascade.objective=pose_gradient", "model.cascade.precondition=none",
                           "model.cascade.target_weight=none", "model.cascade.body_stages=0")),
    # the package's default objective (called pose_gradient with precondition=gauss_newton before it had a name)
    "gauss_newton": ("the package's joint-error target: 5 damped Gauss-Newton steps, joint-metric column weights",
                     ("model.cascade.objective=gauss_newton", "model.cascade.body_stages=0")),
    "euler": ("angle residual q* - q", ("model.cascade.objective=euler", "model.cascade.body_stages=0")),
    "headline": ("angle residual + 2 whole-body stages (the headline model)", HEADLINE),
    "joint_position": ("joint positions, root/torso stages move every joint (Sun et al. 2015)",
                       ("model.cascade.objective=joint_position", "model.cascade.body_stages=0")),
    "joint_position_own": ("joint positions with the angle models' hierarchy and budget",
                           ("model.cascade.objective=joint_position", "model.cascade.group_joints=own",
                            "model.cascade.body_stages=0")),
    # Back-fitting is not the paper's; it is the largest single gain of either model on the full shared
    # mocap (README, "Accuracy levers"), so both sides of the comparison get it.
    "headline_backfit": ("the headline model, all stages' leaves then fine-tuned on the final joint loss",
                         HEADLINE + (BACKFIT,)),
    "joint_position_backfit": ("joint positions (whole-body), all stages' leaves then fine-tuned on the final loss",
                               ("model.cascade.objective=joint_position", "model.cascade.body_stages=0", BACKFIT)),
}


@dataclass(frozen=True)
class Scale:
    """One size of the whole reproduction.

    Attributes:
        name: smoke, machine or paper.
        mocap_data: data overrides when the shared motion capture is used.
        procedural_data: data overrides otherwise.
        fixed: model and learner overrides every run shares.
        sweeps: panel -> (values, the base value every other panel uses).
        baseline: `tools/eval_baselines.py` arguments (beyond data=).
        bench_seconds: timing window of each `cascade_torch.bench` measurement.
    """

    name: str
    mocap_data: Tuple[str, ...]
    procedural_data: Tuple[str, ...]
    fixed: Tuple[str, ...]
    sweeps: Dict[str, Tuple[Tuple[str, ...], str]]
    baseline: Tuple[str, ...]
    bench_seconds: float
    about: str = ""


_EXTRA = ("learner.kind=extra", "learner.bootstrap=true")
# The values of Fig. 5 a, b and d (the paper's); each scale picks its base value among them.
_DEPTHS = ("5", "10", "15", "20")
_TREES = ("1", "8", "16", "24")
_PROBES = ("0.05", "0.08", "0.1", "0.12", "0.15", "0.2", "1.0")
SCALES: Dict[str, Scale] = {
    "smoke": Scale(
        "smoke",
        mocap_data=("+exp=depth15", "data.max_frames=null", "data.views_per_pose=1", "data.min_joint_motion=0.3",
                    "camera=half_res"),
        procedural_data=("+exp=depth15", "data=procedural", "data.max_frames=1500", "data.views_per_pose=1",
                         "data.source.n_clips=30", "data.source.frames_per_clip=100", "camera=half_res"),
        fixed=_EXTRA + ("learner.max_features=0.6", "model.cascade.n_features=200"),
        sweeps={"depth": (_DEPTHS, "10"), "trees": (_TREES, "8"),
                "stages": (("s1_1_1", "s1_2_1", "s2_3_2", "s3_5_3"), "s1_2_1"),
                "probe": (_PROBES, "0.1")},
        baseline=("train_frames=120", "test_frames=120", "offset_frames=40", "tpose_train=8", "tpose_test=4",
                  "clf.n_trees=3"),
        bench_seconds=1.0,
        about="a few minutes: every frame whose joints moved 30 cm since the last kept one, one view, "
              "half the Kinect v2 resolution, 200 features per stage; numbers show that the pipeline "
              "runs, not what the method reaches"),
    "machine": Scale(
        "machine",
        mocap_data=("+exp=depth15", "data.max_frames=null", "data.views_per_pose=1", "data.min_joint_motion=0.1"),
        procedural_data=("+exp=depth15", "data=procedural", "data.max_frames=20000", "data.views_per_pose=1",
                         "data.source.n_clips=200", "data.source.frames_per_clip=150"),
        fixed=_EXTRA + ("learner.max_features=0.6", "model.cascade.n_features=400"),
        sweeps={"depth": (_DEPTHS, "10"), "trees": (_TREES, "8"),
                "stages": (("s1_2_1", "s2_3_2", "s3_5_3", "s5_10_5"), "s2_3_2"),
                "probe": (_PROBES, "0.1")},
        baseline=("train_frames=1500", "test_frames=1000"),
        bench_seconds=3.0,
        about="about an hour on 2 cores: all shared motion capture, every frame whose joints moved 10 cm "
              "since the last kept one, one view per pose, Kinect v2 resolution; around a base of 8 trees of "
              "depth 10 and 2/3/2 stages, cheaper than the paper's 16 trees of depth 15 and 5/10/5 stages"),
    "paper": Scale(
        "paper",
        mocap_data=("+exp=depth15",),
        procedural_data=("+exp=depth15", "data=procedural", "data.max_frames=200000",
                         "data.source.n_clips=1500", "data.source.frames_per_clip=150"),
        fixed=_EXTRA + ("learner.max_features=0.6",),
        sweeps={"depth": (_DEPTHS, "15"), "trees": (_TREES, "16"),
                "stages": (("s1_2_1", "s3_5_3", "s5_10_5", "s8_15_8"), "s5_10_5"),
                "probe": (_PROBES, "0.1")},
        baseline=("train_frames=20000", "test_frames=5000"),
        bench_seconds=5.0,
        about="the paper's §5.1 setting: 200 K frames (ten views per pose), 16 trees of depth 15, "
              "5/10/5 stages; days on 2 cores, meant for a bigger machine"),
}


@dataclass(frozen=True)
class RunSpec:
    """One training run: its folder name and the overrides beyond the data's."""

    name: str
    overrides: Tuple[str, ...]
    tags: Tuple[str, ...] = field(default=(), compare=False)


class ReproduceError(RuntimeError):
    """A run of the reproduction failed, or its output folder holds another configuration."""


def mocap_available() -> bool:
    """Whether the shared motion capture can be found where the data config looks."""
    root = os.environ.get("CASCADE_MOCAP_DIR")
    path = Path(root) if root else ROOT.parent / "shared" / "data"
    return path.is_dir() and any(path.iterdir())


def plan(scale: Scale) -> List[RunSpec]:
    """Every training run of the report, each once (shared settings give one run).

    Returns:
        The base run first (it builds the dataset the others reuse), then the rest.
    """
    base = {PANELS[p][0]: v for p, (_, v) in scale.sweeps.items()}

    def settings(**change: str) -> Tuple[str, ...]:
        s = dict(base, **change)
        return tuple(f"{k}={s[k]}" for k in sorted(s))

    runs: Dict[Tuple[str, ...], RunSpec] = {}

    def add(name: str, ov: Tuple[str, ...], tag: str) -> None:
        key = tuple(ov)
        old = runs.get(key)
        runs[key] = RunSpec(old.name if old else name, key, (old.tags if old else ()) + (tag,))

    add("base", settings() + HEADLINE, "base")
    for panel, (values, _) in scale.sweeps.items():
        key = PANELS[panel][0]
        for v in values:
            add(f"{panel}-{v}", settings(**{key: v}) + HEADLINE, f"{panel}={v}")
    for name, (_, ov) in OBJECTIVES.items():
        add(f"objective-{name}", settings() + ov, f"objective={name}")
    add("protocol-random_frame", settings() + HEADLINE + ("data.protocol=random_frame",), "protocol=random_frame")
    return list(runs.values())


def _tail(path: Path, n: int = 3) -> str:
    try:
        lines = path.read_text(errors="replace").replace("\r", "\n").splitlines()
    except OSError:
        return ""
    return " | ".join(x for x in lines[-n:] if x.strip())


def _finished(run_dir: Path, overrides: Sequence[str]) -> Optional[Dict[str, Any]]:
    """The run's metrics if it finished with these overrides; None if it has not finished.

    Raises:
        ReproduceError: the folder holds a run made with other overrides.
    """
    stamp = run_dir / "reproduce.json"
    if stamp.exists():
        made = json.loads(stamp.read_text()).get("overrides")
        if made != list(overrides):
            raise ReproduceError(f"{run_dir} holds a run of other settings ({made}); expected {list(overrides)}: "
                                 f"use another out= folder")
    m = run_dir / "metrics.json"
    if m.exists():
        metrics = json.loads(m.read_text())
        if metrics.get("status") == "finished":
            return metrics
    return None


def train(spec: RunSpec, data: Sequence[str], out: Path, n_jobs: int) -> Dict[str, Any]:
    """Train (or continue, or reuse) one run; returns its metrics.json.

    Raises:
        ReproduceError: the training command failed (its log's last lines say why).
    """
    run_dir = out / "runs" / spec.name
    overrides = list(data) + list(spec.overrides)
    done = _finished(run_dir, overrides)
    if done is not None:
        return done
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "reproduce.json").write_text(json.dumps({"overrides": overrides}, indent=1))
    log = out / "logs" / f"{spec.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "cascade_torch.train", *overrides, f"learner.n_jobs={n_jobs}", "resume=true",
           f"hydra.run.dir={run_dir}", f"paths.dataset_cache={out / 'datasets'}", "n_log_images=0"]
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT).returncode
    done = _finished(run_dir, overrides)
    if rc != 0 or done is None:
        raise ReproduceError(f"run {spec.name} failed (exit {rc}; log {log}): {_tail(log)}")
    return done


def _call(cmd: List[str], log: Path, what: str) -> str:
    """Run a command (stderr to `log`); returns its stdout.

    Raises:
        ReproduceError: it failed (the log's last lines say why).
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as err:
        p = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
    if p.returncode != 0:
        raise ReproduceError(f"{what} failed (exit {p.returncode}; log {log}): {_tail(log)} {p.stdout[-300:]}")
    return p.stdout


def _json_of(cmd: List[str], log: Path, what: str) -> Dict[str, Any]:
    """Run a command whose last stdout line is one JSON object; returns it."""
    lines = [x for x in _call(cmd, log, what).splitlines() if x.strip()]
    try:
        return json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        raise ReproduceError(f"{what} printed no JSON line (log {log})") from None


def body_parts_baseline(scale: Scale, dataset: str, out: Path, seed: int) -> Dict[str, Any]:
    """The Kinect-like baseline on the dataset's test split (reused once written)."""
    path = out / "runs" / "body_parts.json"
    if path.exists():
        return json.loads(path.read_text())
    res = _json_of([sys.executable, str(ROOT / "tools" / "eval_baselines.py"), f"data={dataset}", f"seed={seed}",
                    "progress=false", *scale.baseline], out / "logs" / "body_parts.log", "the body-part baseline")
    path.write_text(json.dumps(res))
    return res


def bench(name: str, run_dir: Path, out: Path, seconds: float) -> Dict[str, Any]:
    """Export a run's model to TorchScript and time it (reused once written)."""
    path = run_dir / "bench.json"
    if path.exists():
        return json.loads(path.read_text())
    ts = run_dir / "model.ts"
    if not ts.exists():
        _call([sys.executable, "-m", "cascade_torch.export", f"checkpoint={run_dir / 'model.safetensors'}",
               f"out={ts}"], out / "logs" / f"export-{name}.log", f"export of {name}")
    res = _json_of([sys.executable, "-m", "cascade_torch.bench", f"model={ts}", "threads=2", "batch_size=256",
                    f"seconds={seconds}"], out / "logs" / f"bench-{name}.log", f"bench of {name}")
    path.write_text(json.dumps(res))
    return res


# ------------------------------------------------------------------------------- report
def _test(m: Dict[str, Any]) -> Dict[str, Any]:
    return m.get("test", m)


def _fmt(v: Any, nd: int = 2) -> str:
    if isinstance(v, (int, float)) and math.isfinite(float(v)):
        return f"{float(v):.{nd}f}"
    return "-"


def _pct(v: Any) -> str:
    return f"{100 * float(v):.0f} %" if isinstance(v, (int, float)) else "-"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    os.replace(tmp, path)


def _write_png(path: Path, img) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise ReproduceError(f"could not write {tmp}")
    os.replace(tmp, path)


def _curve(m: Dict[str, Any], max_cm: float = 15.0) -> Tuple[List[float], List[float]]:
    c = accuracy_curve_of(m)
    if c is None:
        return [], []
    n = sum(x <= max_cm for x in c[0])
    return c[0][:n], c[1][:n]


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, torch {torch.__version__}"


def _commit() -> str:
    try:
        p = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        return p.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def write_report(scale: Scale, data_kind: str, command: str, runs: Dict[str, Dict[str, Any]],
                 baseline: Dict[str, Any], fps: Dict[str, Dict[str, Any]], doc: Path, jobs: int,
                 specs: Sequence[RunSpec]) -> Path:
    """Draw the figures, write the CSV tables and the markdown report.

    Args:
        runs: run name -> metrics.json of every finished training run.
        baseline: the body-part baseline's result (`tools/eval_baselines.py`).
        fps: method -> `cascade_torch.bench` result.
        doc: the report's path; figures and CSV go to `doc.parent / "reproduction"`.
        specs: the planned runs (their tags say which panel a run belongs to).

    Returns:
        The report's path.
    """
    figdir = doc.parent / "reproduction"
    figdir.mkdir(parents=True, exist_ok=True)
    rel = figdir.name
    by_tag = {t: s.name for s in specs for t in s.tags}
    base = runs[by_tag["base"]]
    ds = base.get("dataset", {})
    frames = ds.get("frames", {})
    lines: List[str] = [
        "# Reproducing the paper: Fig. 5, Fig. 8, §5.2, Table 1 and the two protocols",
        "",
        f"Made by `{command}` at commit {_commit()} on {_dt.date.today().isoformat()}.",
        "",
        f"- **Scale** `{scale.name}`: {scale.about}.",
        f"- **Data**: {data_kind}; dataset `{ds.get('hash', '?')}`: {frames.get('train', '?')} training, "
        f"{frames.get('val', '?')} validation, {frames.get('test', '?')} test frames (protocol `clip`: whole clips "
        f"held out, unless a row says `random_frame`).",
        f"- **Machine**: {_machine()}; {jobs} training run(s) at a time (training times include that sharing).",
        f"- **Every run** shares `{' '.join(scale.mocap_data if 'motion capture' in data_kind else scale.procedural_data)}"
        f" {' '.join(scale.fixed)}`; the headline model adds `{' '.join(HEADLINE)}`. Errors are mean joint errors "
        f"on the test split with bones estimated from each body's T-pose frame (the paper's §3 calibration), "
        f"unless a column says otherwise.",
        "",
    ]
    verdicts: List[str] = []

    # Fig. 5 a, b, d: accuracy curves per swept value, the paper's points as squares.
    lines += ["## Fig. 5: hyper-parameters", ""]
    fig5_rows: List[List[Any]] = []
    curve_rows: List[List[Any]] = []
    for panel, (values, basev) in scale.sweeps.items():
        key, letter, title = PANELS[panel]
        names = [by_tag[f"{panel}={v}"] for v in values]
        ms = [runs[n] for n in names]
        curves, points = [], []
        for i, (v, m) in enumerate(zip(values, ms)):
            xs, ys = _curve(m)
            curves.append((f"{title.split(' (')[0]} {v}", xs, ys))
            curve_rows += [[panel, v, x, y] for x, y in zip(xs, ys)]
            if v in PAPER_POINTS.get(panel, {}):
                p4, p6 = PAPER_POINTS[panel][v]
                points.append((i, [4.0, 6.0], [p4, p6]))
            t = _test(m)
            fig5_rows.append([panel, v, _fmt(t.get("mean_joint_error_cm")), _fmt(t.get("frac_under_4cm"), 3),
                              _fmt(t.get("frac_under_6cm"), 3), _fmt(m.get("train_time_s"), 0),
                              *[_pct(x) for x in PAPER_POINTS.get(panel, {}).get(v, ("", ""))]])
        png = f"fig5{letter}_{panel}.png"
        if panel == "stages":
            stage_curves = []
            for v, m in zip(values, ms):
                pts = [(i + 1, h["val_error_cm"]) for i, h in enumerate(m.get("history", []))
                       if isinstance(h.get("val_error_cm"), (int, float))]
                stage_curves.append((f"stages {v}", [p[0] for p in pts], [p[1] for p in pts]))
            img = draw_curves(stage_curves, "Fig. 5c: validation mean joint error after each stage",
                              "stage", "mean joint error (cm)", markers=True, legend="top-right")
        else:
            img = draw_curves(curves, f"Fig. 5{letter}: {title}", "D: mean joint error threshold (cm)",
                              "fraction of test frames under D", x_range=(0.0, 15.0), y_range=(0.0, 1.0),
                              points=points,
                              note="squares: the paper's quoted points (200 K frames)" if points else "",
                              legend="top-left")
        _write_png(figdir / png, img)
        errs = {v: float(_test(m).get("mean_joint_error_cm", float("inf"))) for v, m in zip(values, ms)}
        best = min(errs, key=errs.get)
        lines += [f"### Fig. 5{letter}: {title}", "", f"![Fig. 5{letter}]({rel}/{png})", ""]
        lines += [_md_table(["value", "mean error (cm)", "under 4 cm", "under 6 cm", "training (s)",
                             "paper: under 4 cm", "paper: under 6 cm"],
                            [r[1:] for r in fig5_rows if r[0] == panel]), ""]
        if panel == "stages" and len(values) < 2:
            verdicts.append(f"Fig. 5c (stages): one stage count only ({values[0]}): nothing to compare at this scale.")
        elif panel == "stages":
            # The paper's claim is that the error is flat by 5/10/5, not that more stages hurt.
            last, prev = values[-1], values[-2]
            gain = errs[prev] - errs[last]
            flat = gain < 0.05 * errs[prev]
            verdicts.append(f"Fig. 5c (stages): the paper finds the error flat by 5/10/5 stages; here going from "
                            f"{prev} to {last} changes it by {-gain:+.2f} cm ({errs[prev]:.2f} -> {errs[last]:.2f} cm)"
                            f" -> **{'flat: holds' if flat else 'not flat yet within these stage counts'}**.")
        else:
            holds = best == PAPER_BEST[panel]
            verdicts.append(f"Fig. 5{letter} ({title}): the paper's best is {PAPER_BEST[panel]}; here {best} "
                            f"({errs[best]:.2f} cm; {', '.join(f'{v}: {e:.2f}' for v, e in errs.items())}) -> "
                            f"**{'holds' if holds else 'does not hold'} here**.")
        lines += [verdicts[-1], ""]
    _write_csv(figdir / "fig5.csv", ["panel", "value", "mean_joint_error_cm", "frac_under_4cm", "frac_under_6cm",
                                     "train_time_s", "paper_frac_under_4cm", "paper_frac_under_6cm"], fig5_rows)
    _write_csv(figdir / "fig5_curves.csv", ["panel", "value", "threshold_cm", "fraction_under"], curve_rows)

    # Fig. 8: per-joint RMSE of the three methods.
    kin, jp = runs[by_tag["base"]], runs[by_tag["objective=joint_position"]]
    joints = list(_test(kin).get("per_joint_rmse_cm", {}))
    methods = [("kinematic cascade (headline)", _test(kin).get("per_joint_rmse_cm", {}),
                _test(kin).get("mean_joint_error_cm"), PAPER_MEAN_CM["kinematic"]),
               ("joint-position cascade (Sun et al.)", _test(jp).get("per_joint_rmse_cm", {}),
                _test(jp).get("mean_joint_error_cm"), PAPER_MEAN_CM["joint_position"]),
               ("Kinect-like body parts", baseline.get("per_joint_rmse_cm", {}),
                baseline.get("mean_joint_error_cm"), PAPER_MEAN_CM["body_parts"])]
    series = [(name, [float(r.get(j, float("nan"))) for j in joints]) for name, r, _, _ in methods]
    hl = [(i, pm, f"paper's mean: {name.split(' (')[0]} {pm:.2f} cm") for i, (name, _, _, pm) in enumerate(methods)]
    _write_png(figdir / "fig8_per_joint.png",
               draw_bars(joints, series, "Fig. 8: per-joint RMSE on the test split (cm)", "RMSE (cm)", hlines=hl))
    _write_csv(figdir / "fig8.csv", ["joint"] + [n for n, _, _, _ in methods],
               [[j] + [_fmt(r.get(j), 3) for _, r, _, _ in methods] for j in joints]
               + [["mean_joint_error"] + [_fmt(m, 3) for _, _, m, _ in methods],
                  ["paper_mean_joint_error"] + [p for _, _, _, p in methods]])
    lines += ["## Fig. 8: per-joint RMSE of the three methods", "", f"![Fig. 8]({rel}/fig8_per_joint.png)", "",
              _md_table(["method", "mean joint error (cm)", "paper (cm)"],
                        [[n, _fmt(m), _fmt(p)] for n, _, m, p in methods]), "",
              f"The body-part baseline is scored on {baseline.get('n_frames', '?')} evenly spaced test frames "
              f"(trained on `{' '.join(scale.baseline)}`); the cascades on the whole test split. Per joint: "
              f"`reproduction/fig8.csv`.", ""]
    order = sorted(range(3), key=lambda i: methods[i][2] if isinstance(methods[i][2], (int, float)) else 1e9)
    holds = order == [0, 1, 2]
    verdicts.append("Fig. 8: the paper ranks kinematic cascade < joint-position cascade < body parts (2.44 / 5.53 / "
                    f"7.62 cm); here {' < '.join(methods[i][0].split(' (')[0] for i in order)} ("
                    f"{' / '.join(_fmt(methods[i][2]) for i in order)} cm) -> **{'holds' if holds else 'does not hold'}"
                    f" here**.")
    lines += [verdicts[-1], ""]

    # §5.2: the objectives.
    obj_rows, obj_curves = [], []
    for name, (what, _) in OBJECTIVES.items():
        m = runs[by_tag[f"objective={name}"]]
        t = _test(m)
        obj_rows.append([name, what, _fmt(t.get("mean_joint_error_cm")), _fmt(t.get("mean_joint_error_cm_true_bones")),
                         _pct(t.get("frac_under_4cm")), _pct(t.get("frac_under_6cm")),
                         f"{float(t.get('bone_length_error_cm', float('nan'))):.1e}", m.get("n_stages", "-"),
                         _fmt(m.get("train_time_s"), 0)])
        obj_curves.append((name, *_curve(m)))
    _write_png(figdir / "objectives.png",
               draw_curves(obj_curves, "§5.2: the objectives, accuracy on the test split",
                           "D: mean joint error threshold (cm)", "fraction of test frames under D",
                           x_range=(0.0, 15.0), y_range=(0.0, 1.0)))
    header = ["objective", "what it computes", "mean error (cm)", "true bones (cm)", "under 4 cm", "under 6 cm",
              "bone-length error (cm)", "stages", "training (s)"]
    _write_csv(figdir / "objectives.csv", header, obj_rows)
    e = {r[0]: float(r[2]) if r[2] != "-" else float("inf") for r in obj_rows}
    angle = min(e["headline"], e["euler"], e["gauss_newton"])

    def holds(a: float, b: float) -> str:
        return "holds" if a < b else "does not hold"

    verdicts.append(f"§5.2: the paper's kinematic pose gradient beats joint positions (2.44 against 5.53 cm). Eq. 3 "
                    f"verbatim here: {e['pose_gradient_eq3']:.2f} cm, the best angle model {angle:.2f} cm, "
                    f"joint positions {e['joint_position']:.2f} cm (with the angle models' hierarchy "
                    f"{e['joint_position_own']:.2f} cm) -> **{holds(angle, e['joint_position'])} here** against the "
                    f"whole-body joint regressor, **{holds(angle, e['joint_position_own'])}** against the one with the "
                    f"same hierarchy; with back-fitting on both sides, {e['headline_backfit']:.2f} against "
                    f"{e['joint_position_backfit']:.2f} cm -> **"
                    f"{holds(e['headline_backfit'], e['joint_position_backfit'])}**; bone lengths stay exact only with "
                    f"the angle models.")
    lines += ["## §5.2: the objectives", "", f"![objectives]({rel}/objectives.png)", "", _md_table(header, obj_rows),
              "", verdicts[-1], ""]

    # Table 1: frames per second.
    rows = []
    for key, label in (("kinematic", "kinematic cascade (headline)"), ("joint_position", "joint-position cascade")):
        r = fps.get(key, {})
        rows.append([label, _fmt(r.get("fps_single_frame_1thread"), 0), _fmt(r.get("fps_batched"), 0),
                     _fmt(r.get("ms_per_frame_p50"), 2), PAPER_FPS[key]])
    bp_ms = baseline.get("timings", {}).get("ms_per_frame")
    rows.append(["Kinect-like body parts (eager PyTorch, chunks of frames)", "-",
                 _fmt(1000.0 / bp_ms, 0) if bp_ms else "-", _fmt(bp_ms, 2), PAPER_FPS["body_parts"]])
    header = ["method", "fps, one frame, 1 thread", "fps, batches of 256, 2 threads", "ms per frame (p50)",
              "paper"]
    _write_csv(figdir / "table1_fps.csv", header, rows)
    one = fps.get("kinematic", {}).get("fps_single_frame_1thread")
    verdicts.append(f"Table 1: the paper runs its kinematic cascade at 100 fps on one CPU thread; here "
                    f"{_fmt(one, 0)} fps -> **{'holds' if isinstance(one, (int, float)) and one >= 100 else 'does not hold'}"
                    f" here** (fast runtime, TorchScript, this machine).")
    lines += ["## Table 1: computing efficiency", "", _md_table(header, rows), "",
              "Cascades: `python -m cascade_torch.export` then `python -m cascade_torch.bench threads=2 "
              "batch_size=256` on the exported TorchScript file. The angle models run on the fast runtime "
              "(`runtime/compile.py`); a joint-position model's state is joint positions, not angles, so it "
              "exports as the scripted eager cascade, which is why it is the slower one here (the paper's is "
              "faster: no forward kinematics). Timings share the machine with whatever else runs on it.", "",
              verdicts[-1], ""]

    # Both protocols.
    clip, rnd = runs[by_tag["base"]], runs[by_tag["protocol=random_frame"]]
    rows, pcurves = [], []
    for name, m in (("clip (whole clips held out)", clip), ("random_frame (the paper's)", rnd)):
        t = _test(m)
        rows.append([name, _fmt(t.get("mean_joint_error_cm")), _pct(t.get("frac_under_4cm")),
                     _pct(t.get("frac_under_6cm")), t.get("n_frames", "-")])
        pcurves.append((name, *_curve(m)))
    _write_png(figdir / "protocols.png",
               draw_curves(pcurves, "the headline model under both protocols", "D: mean joint error threshold (cm)",
                           "fraction of test frames under D", x_range=(0.0, 15.0), y_range=(0.0, 1.0)))
    header = ["protocol", "mean error (cm)", "under 4 cm", "under 6 cm", "test frames"]
    _write_csv(figdir / "protocols.csv", header, rows)
    gap = float(_test(clip).get("mean_joint_error_cm", float("nan"))) - float(
        _test(rnd).get("mean_joint_error_cm", float("nan")))
    verdicts.append(f"Protocols: held-out clips cost {gap:+.2f} cm against random frames. Under the random-frame split "
                    f"test frames have neighbours of the same clip (nearby frames, similar poses) in training, so it "
                    f"measures interpolation between seen motions; whole held-out clips measure what a user sees "
                    f"on a new person and motion. The paper's 2.44 cm is a random-frame figure.")
    lines += ["## Both protocols (random frames and whole clips)", "", f"![protocols]({rel}/protocols.png)", "",
              _md_table(header, rows), "", verdicts[-1], ""]

    lines = lines[:9] + ["## Where the paper's claims hold here", ""] + [f"- {v}" for v in verdicts] + [""] + lines[9:]
    lines += ["## Files", "", "Every number above is in the CSV files of `reproduction/`; each training run's folder "
              "(metrics.json, per_joint_rmse.txt, TensorBoard logs, model) is under the command's `out=` folder, "
              "`runs/<name>`.", ""]
    tmp = doc.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, doc)
    return doc


# ------------------------------------------------------------------------------- main
SPEC: Dict[str, Any] = {"scale": "smoke", "out": None, "doc": None, "jobs": None, "data": "auto", "seed": 0,
                        "bench_seconds": None}


def parse(argv: Sequence[str]) -> Dict[str, Any]:
    """`key=value` arguments over SPEC's defaults.

    Raises:
        SystemExit: an unknown key, a malformed argument or a bad value.
    """
    cfg = dict(SPEC)
    for a in argv:
        if "=" not in a:
            raise SystemExit(f"reproduce: arguments are key=value, got {a!r} (keys: {', '.join(SPEC)})")
        k, v = a.split("=", 1)
        if k not in SPEC:
            raise SystemExit(f"reproduce: unknown key {k!r} (keys: {', '.join(SPEC)})")
        cfg[k] = v
    if cfg["scale"] not in SCALES:
        raise SystemExit(f"reproduce: scale must be one of {', '.join(SCALES)}, got {cfg['scale']!r}")
    if cfg["data"] not in ("auto", "mocap", "procedural"):
        raise SystemExit(f"reproduce: data must be auto, mocap or procedural, got {cfg['data']!r}")
    try:
        cfg["seed"] = int(cfg["seed"])
        cfg["jobs"] = int(cfg["jobs"]) if cfg["jobs"] is not None else min(2, os.cpu_count() or 1)
        cfg["bench_seconds"] = float(cfg["bench_seconds"]) if cfg["bench_seconds"] is not None else None
    except ValueError as e:
        raise SystemExit(f"reproduce: seed and jobs must be integers, bench_seconds a number: {e}") from None
    if cfg["jobs"] < 1:
        raise SystemExit(f"reproduce: jobs must be >= 1, got {cfg['jobs']}")
    return cfg


def main(argv: Sequence[str]) -> Path:
    cfg = parse(argv)
    scale = SCALES[cfg["scale"]]
    out = Path(cfg["out"] or ROOT / "outputs" / "reproduce" / scale.name).resolve()
    doc = Path(cfg["doc"]).resolve() if cfg["doc"] else out / "reproduction.md"
    use_mocap = cfg["data"] == "mocap" or (cfg["data"] == "auto" and mocap_available())
    if cfg["data"] == "mocap" and not mocap_available():
        raise SystemExit("reproduce: data=mocap but no motion capture in $CASCADE_MOCAP_DIR or ../shared/data")
    data = (scale.mocap_data if use_mocap else scale.procedural_data) + (f"seed={cfg['seed']}",) + scale.fixed
    data_kind = ("the shared real motion capture (CMU 01, CMU 131, Bandai-Namco 1)" if use_mocap
                 else "the embedded procedural motion (no shared motion capture was found)")
    specs = plan(scale)
    jobs = cfg["jobs"]
    n_jobs = max(1, (os.cpu_count() or 1) // jobs)
    t0 = time.perf_counter()
    runs: Dict[str, Dict[str, Any]] = {}
    bar = tqdm(total=len(specs) + 3, desc=f"reproduce {scale.name}", unit="step", file=sys.stderr)
    # The first run builds the dataset every other run reads: it goes alone.
    runs[specs[0].name] = train(specs[0], data, out, max(1, os.cpu_count() or 1))
    bar.update(1)
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for spec, m in zip(specs[1:], pool.map(lambda s: train(s, data, out, n_jobs), specs[1:])):
            runs[spec.name] = m
            bar.update(1)
    baseline = body_parts_baseline(scale, runs[specs[0].name]["dataset"]["path"], out, cfg["seed"])
    bar.update(1)
    secs = cfg["bench_seconds"] or scale.bench_seconds
    by_tag = {t: s.name for s in specs for t in s.tags}
    fps = {key: bench(key, out / "runs" / by_tag[tag], out, secs)
           for key, tag in (("kinematic", "base"), ("joint_position", "objective=joint_position"))}
    bar.update(2)
    bar.close()
    command = "python tools/reproduce.py " + " ".join(argv)
    path = write_report(scale, data_kind, command.strip(), runs, baseline, fps, doc, jobs, specs)
    print(f"reproduce {scale.name}: {len(specs)} training runs, the baseline and 2 timings in "
          f"{time.perf_counter() - t0:.0f} s; report {path}")
    return path


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except ReproduceError as exc:
        print(f"reproduce: {exc}", file=sys.stderr)
        sys.exit(1)
