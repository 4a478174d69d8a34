"""Evaluation reports of a completion run: per-scan and dataset metrics as markdown, CSV and JSON, with pictures.

The numbers come from :mod:`lidpm_data.metrics`; this module iterates scans, accumulates, draws and writes:

- :class:`ScanCase` — one scan to score: its GT and one prediction per method (``model``, baselines such as
  ``input``), already put through the protocol (see :func:`store_cases` for a store).
- :func:`run_evaluation` — scores every case (every method against the same GT), draws the BEV pictures of the
  chosen scans, returns an :class:`Evaluation`.
- :func:`write_report` — ``report.md``, ``scans.csv``, ``dataset.csv``, ``metrics.json``, ``summary.png`` and
  ``config.json`` in a folder; :func:`atomic_dir` makes the folder appear only when everything is written.

Matplotlib runs through the Agg canvas (no pyplot, no display) and is imported inside the drawing functions.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from lidpm_data import metrics as M

MODEL = "model"
"""Method name of the completion run in every table."""
BASELINES = ("scan", "fused", "input")
"""Known baselines, scored like the model. ``scan``: the whole raw scan within the model's input range
(min_range < d < max_range): what a user has without any model (the first baseline: the report's deltas are
against it). ``fused``: the run's fused scene (the whole raw scan plus the completed points where it saw nothing;
what ``complete --resample`` resimulates). ``input``: the conditioning
scan the model saw (18K FPS points, or the run's ``n_cond``) repeated K = 10 times; never reported without
``scan`` (it holds a fraction of the scan's points)."""
K_DUPLICATION = 10
"""LiDiff/LiDPM repeat the 18K scan 10 times to build the 180K start cloud."""

LOWER_IS_BETTER = {"cd", "jsd_3d", "jsd_bev"}
TITLES = {"cd": "CD", "jsd_3d": "JSD 3D", "jsd_bev": "JSD BEV", "iou_0.5": "IoU 0.5", "iou_0.2": "IoU 0.2",
          "iou_0.1": "IoU 0.1", "precision": "Precision", "recall": "Recall", "fscore": "F-score"}
MAX_MARKDOWN_ROWS = 500
"""Beyond this many per-scan rows the markdown report points to ``scans.csv``."""


class EvaluateConfig(BaseModel):
    """What an evaluation report was made from; saved as ``config.json`` beside the report."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["lidpm-evaluate"] = "lidpm-evaluate"
    version: str
    store: str
    run: str
    baselines: list[str] = []
    max_range: float = M.MAX_RANGE
    max_images: int = 50
    n_cond: int | None = None
    """The run's condition budget (the ``input`` baseline uses the same number of scan points)."""
    stage: str = "final"
    """The run's cloud that was scored: final (refined when the run was refined), diffusion or refined."""
    n_scans: int = 0
    created: str = ""


def format_value(key: str, value: float | None) -> str:
    """Human formatting of one metric; IoU is shown x100 like the papers."""
    if value is None or not np.isfinite(value):
        return "nan"
    if key.startswith("iou_"):
        return f"{100 * value:.2f}"
    if key in ("precision", "recall", "fscore"):
        return f"{value:.2f}"
    return f"{value:.4f}"


def metric_unit(key: str) -> str:
    if key.startswith("iou_"):
        return "% (fraction x100)"
    return {"cd": "m", "jsd_3d": "JS distance", "jsd_bev": "JS distance"}.get(key, "%")


def better(key: str, a: float, b: float) -> bool:
    """Whether value ``a`` is strictly better than ``b`` for metric ``key``."""
    if not (np.isfinite(a) and np.isfinite(b)):
        return False
    return a < b if key in LOWER_IS_BETTER else a > b


def jsonable(obj: Any) -> Any:
    """Plain JSON types; non-finite floats become null (strict JSON)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


# ------------------------------------------------------------------------------------------------------ scoring


@dataclass
class ScanCase:
    """One scan to score: GT and predictions (method -> (N, 3)) in the scan frame, after the protocol."""

    seq: str
    index: int
    gt: np.ndarray
    predictions: dict[str, np.ndarray]

    @property
    def name(self) -> str:
        return f"{self.seq}/{self.index:06d}"


@dataclass
class ScanRecord:
    seq: str
    index: int
    results: dict[str, M.ScanMetrics]
    image: str | None = None  # path relative to the report folder


@dataclass
class Evaluation:
    """Per-scan records and one accumulator per method."""

    methods: list[str]
    records: list[ScanRecord] = field(default_factory=list)
    accumulators: dict[str, M.MetricsAccumulator] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for m in self.methods:
            self.accumulators.setdefault(m, M.MetricsAccumulator())

    def summary(self) -> dict[str, dict]:
        return {m: self.accumulators[m].summary() for m in self.methods}


def pick_image_scans(n_scans: int, max_images: int) -> set[int]:
    """Positions of the scans that get pictures: all if ``max_images < 0`` or ``>= n_scans``, else evenly spaced."""
    if max_images == 0 or n_scans == 0:
        return set()
    if max_images < 0 or max_images >= n_scans:
        return set(range(n_scans))
    return {int(i) for i in np.unique(np.linspace(0, n_scans - 1, max_images).round().astype(int))}


def run_evaluation(cases: Iterable[ScanCase], methods: Sequence[str], image_dir: Path | None = None,
                   image_scans: set[int] | None = None,
                   on_scan: Callable[[int, ScanRecord], None] | None = None) -> Evaluation:
    """Score every case with every method; draw ``image_dir/<seq>_<index>.png`` for positions in ``image_scans``."""
    ev = Evaluation(list(methods))
    for pos, case in enumerate(cases):
        missing = [m for m in ev.methods if m not in case.predictions]
        if missing:
            raise ValueError(f"scan {case.name}: no prediction for {', '.join(missing)}")
        gt = M.PreparedCloud(case.gt, f"GT of {case.name}")  # tree and voxel keys shared by every method
        results = {m: ev.accumulators[m].update(case.predictions[m], gt) for m in ev.methods}
        rec = ScanRecord(case.seq, case.index, results)
        if image_dir is not None and image_scans is not None and pos in image_scans:
            image_dir.mkdir(parents=True, exist_ok=True)
            path = image_dir / f"{case.seq}_{case.index:06d}.png"
            draw_scan(case, results, path)
            rec.image = f"{image_dir.name}/{path.name}"
        ev.records.append(rec)
        if on_scan is not None:
            on_scan(pos, rec)
    return ev


def resolve_baselines(baselines: Sequence[str]) -> list[str]:
    """The baselines in their report order; ``input`` brings ``scan`` along (the whole scan beside a part of it)."""
    unknown = sorted(set(baselines) - set(BASELINES))
    if unknown:
        raise ValueError(f"unknown baseline(s) {', '.join(unknown)}; known: {', '.join(BASELINES)}")
    chosen = set(baselines) | ({"scan"} if "input" in baselines else set())
    return [b for b in BASELINES if b in chosen]


def store_cases(st: Any, run: str, keys: Sequence[tuple[str, int]], baselines: Sequence[str] = (),
                max_range: float = M.MAX_RANGE, n_cond: int | None = None,
                min_range: float = 3.5, stage: str = "final") -> Iterator[ScanCase]:
    """Cases of a completion run in a store, under LiDiff's protocol.

    ``st`` needs ``pose(seq, i) -> 4x4``, ``read_raw(seq, i) -> ((N, 4), labels)``, ``read_run(run, seq, i) ->
    (K, 3)``, the map as ``map_index(seq)`` + ``map_rows(seq, ranges)`` (only the columns near each pose are read)
    or else ``read_map(seq) -> (points, labels)`` (read once per sequence), and, for the ``input`` baseline,
    ``read_samples(seq, i)['scan']``; for ``fused``, the run's fused scenes (``fused_keys``/``read_fused``, or
    the raw scan and the run, fused now). ``scan`` is the raw scan with ``min_range < d < max_range`` (the
    model's input range). ``n_cond``: the run's condition budget; when it is not the stored sample's
    size (the ``tiny`` model completes from 2K points), the ``input`` baseline is the same FPS of the cropped
    input (``read_input``) the model was given, repeated 10x — what the model itself started from.
    GT per scan: :func:`lidpm_data.metrics.ground_truth_for_scan` (on the nearby map rows, a superset of the
    50 m ball, so the result is the same); predictions cropped to
    ``d < max_range``. ``stage``: which cloud of the run is scored (``final``, ``diffusion`` or ``refined``;
    ``read_run(run, seq, i, stage=...)``).
    """
    resolve_baselines(baselines)  # unknown names fail here
    indexed = hasattr(st, "map_index") and hasattr(st, "map_rows")
    cur_seq, cur_map = None, None
    for seq, i in keys:
        pose = np.asarray(st.pose(seq, i), dtype=np.float64)
        if seq != cur_seq:
            cur_seq, cur_map = seq, (st.map_index(seq) if indexed else np.asarray(st.read_map(seq)[0]))
        near = st.map_rows(seq, cur_map.ranges_near(pose[:3, 3], max_range))[0] if indexed else cur_map
        raw, _ = st.read_raw(seq, i)
        gt = M.ground_truth_for_scan(near, pose, np.asarray(raw)[:, :3], max_range)
        cloud = st.read_run(run, seq, i) if stage == "final" else st.read_run(run, seq, i, stage=stage)
        preds = {MODEL: M.crop_prediction(cloud, max_range)}
        if "fused" in baselines:
            from .resampling import fused_scene

            preds["fused"] = M.crop_prediction(fused_scene(st, run, seq, i)[0], max_range)
        if "scan" in baselines:
            from lidpm_data.geometry import range_mask

            xyz = np.asarray(raw)[:, :3]
            preds["scan"] = M.crop_prediction(xyz[range_mask(xyz, min_range, max_range)], max_range)
        if "input" in baselines:
            scan = np.asarray(st.read_samples(seq, i)["scan"])[:, :3]
            if n_cond is not None and n_cond != len(scan):
                from lidpm_data.geometry import fps_sample

                scan = fps_sample(st.read_input(seq, i), n_cond)
            preds["input"] = M.crop_prediction(np.tile(scan, (K_DUPLICATION, 1)), max_range)
        yield ScanCase(seq, int(i), gt, preds)


# ------------------------------------------------------------------------------------------------------ drawing


BEV_VOXEL = 0.25
"""Cell size (m) of the pictures' bird's-eye views: occupied 0.25 m voxels per column (a car spans ~18 x 7 cells)."""
PANEL_INCHES = 5.6
"""Side of one panel of a per-scan picture: 560 px at :data:`PICTURE_DPI`."""
PICTURE_DPI = 100
ERROR_COLOURS = {"TP (both)": (0.6, 0.6, 0.6), "FP (prediction only)": (0.85, 0.1, 0.1),
                 "FN (GT only)": (0.1, 0.3, 0.9)}


def _bev_counts(points: np.ndarray, voxel: float = BEV_VOXEL) -> np.ndarray:
    """(n, n) occupied ``voxel`` cells per (x, y) column over [-50, 50] m, indexed [ix, iy]."""
    return M.SparseHistogram.of(points, voxel).bev().to_dense(bev=True)


def _error_rgb(gt_bev: np.ndarray, bev: np.ndarray) -> np.ndarray:
    g, p = gt_bev > 0, bev > 0
    err = np.ones((*g.shape, 3))
    tp, fp, fn = ERROR_COLOURS.values()
    err[g & p] = tp
    err[~g & p] = fp
    err[g & ~p] = fn
    return err


def scan_figure(case: ScanCase, results: Mapping[str, M.ScanMetrics]):
    """The per-scan figure, a grid of square panels of :data:`PANEL_INCHES` (about 560 px): the ground truth
    beside a key (the scores of this scan, the colour bar of the counts, the legend of the error colours),
    then one row per method — its prediction (occupied cells per column, on the ground truth's colour scale)
    beside its error map (TP grey, FP red, FN blue)."""
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch
    from matplotlib.ticker import FuncFormatter, NullFormatter

    R = M.MAX_RANGE
    extent = (-R, R, -R, R)
    gt_bev = _bev_counts(case.gt)
    bevs = {m: _bev_counts(case.predictions[m]) for m in results}
    vmax = max([1.0, float(gt_bev.max()), *(float(b.max()) for b in bevs.values())])
    norm = LogNorm(vmin=1, vmax=max(vmax, 2.0))
    P, left, gap, right, top, above, below = PANEL_INCHES, 0.9, 1.0, 0.4, 0.7, 0.45, 0.6
    rows = 1 + len(results)
    width, height = left + 2 * P + gap + right, top + rows * (above + P + below)
    fig = Figure(figsize=(width, height), dpi=PICTURE_DPI)

    def panel(row: int, col: int):  # fixed sizes in inches, so every panel is P x P whatever the rows
        x0 = left + col * (P + gap)
        y0 = height - top - row * (above + P + below) - above - P
        return fig.add_axes((x0 / width, y0 / height, P / width, P / height))

    def counts(ax, bev: np.ndarray, title: str):
        im = ax.imshow(np.ma.masked_equal(bev.T, 0), origin="lower", extent=extent, cmap="viridis", norm=norm,
                       interpolation="nearest")
        _frame(ax, title)
        return im

    im = counts(panel(0, 0), gt_bev, f"ground truth ({len(case.gt):,} points)")
    key = panel(0, 1)
    key.axis("off")
    key.set_title("this scan")
    cols = ["cd", "iou_0.5", "iou_0.2", "fscore"]
    cells = [[m] + [format_value(k, r.metrics()[k]) for k in cols] for m, r in results.items()]
    tab = key.table(cellText=cells, colLabels=["method", "CD (m)", "IoU 0.5 (%)", "IoU 0.2 (%)", "F-score"],
                    bbox=(0.0, 0.58, 1.0, 0.4), cellLoc="center")
    tab.auto_set_font_size(False)
    tab.set_fontsize(11)
    cax = key.inset_axes((0.05, 0.42, 0.9, 0.05))
    bar = fig.colorbar(im, cax=cax, orientation="horizontal")
    bar.set_label(f"prediction and ground truth: occupied {BEV_VOXEL:g} m voxels per column")
    bar.ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    bar.ax.xaxis.set_minor_formatter(NullFormatter())
    key.legend(handles=[Patch(color=c, label=n) for n, c in ERROR_COLOURS.items()], loc="lower center",
               title="error maps: occupied columns", ncols=1)
    for k, (m, r) in enumerate(results.items(), start=1):
        met = r.metrics()
        counts(panel(k, 0), bevs[m], f"{m}: prediction ({r.n_pred:,} points)")
        ax = panel(k, 1)
        ax.imshow(np.transpose(_error_rgb(gt_bev, bevs[m]), (1, 0, 2)), origin="lower", extent=extent,
                  interpolation="nearest")
        _frame(ax, f"{m}: error   CD {format_value('cd', met['cd'])} m, "
                   f"IoU 0.5 {format_value('iou_0.5', met['iou_0.5'])} %")
    fig.suptitle(f"scan {case.name}: bird's-eye view, {BEV_VOXEL:g} m cells, sensor at the triangle", fontsize=15,
                 y=1 - 0.25 / height)
    return fig


def _frame(ax, title: str) -> None:
    ax.plot(0, 0, marker="^", color="k", markersize=7)
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_scan(case: ScanCase, results: Mapping[str, M.ScanMetrics], path: Path) -> Path:
    """:func:`scan_figure` as a PNG."""
    with _readable():
        scan_figure(case, results).savefig(path)
    return path


def _readable():
    """Matplotlib settings of every report picture: fonts that read at 100 % zoom (12 px and more)."""
    import matplotlib

    return matplotlib.rc_context({"font.size": 12, "axes.titlesize": 13, "axes.labelsize": 12,
                                  "xtick.labelsize": 11, "ytick.labelsize": 11, "legend.fontsize": 11,
                                  "legend.title_fontsize": 11})


def draw_summary(ev: Evaluation, path: Path) -> Path:
    """:func:`summary_figure` as a PNG."""
    with _readable():
        summary_figure(ev).savefig(path)
    return path


def summary_figure(ev: Evaluation):
    """Dataset bars per method (values written on them), per-scan Chamfer distance and the mean precision /
    recall / F-score curves (colour: method; line style: P, R, F), at sizes readable at 100 %."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    summ = ev.summary()
    fig = Figure(figsize=(16, 11), dpi=PICTURE_DPI, layout="constrained")
    (a1, a2), (a3, a4) = fig.subplots(2, 2)
    width = 0.8 / max(1, len(ev.methods))
    pct_keys = ["iou_0.5", "iou_0.2", "iou_0.1", "precision", "recall", "fscore"]
    low_keys = ["cd", "jsd_3d", "jsd_bev"]
    label_size = 10 if len(ev.methods) <= 3 else 9
    for j, m in enumerate(ev.methods):
        s = summ[m]
        vals = np.nan_to_num([100 * s[k] if k.startswith("iou_") else s[k] for k in pct_keys])
        color = f"C{j}"
        bars = a1.bar(np.arange(len(pct_keys)) + j * width, vals, width, label=m, color=color)
        a1.bar_label(bars, fmt="%.1f", fontsize=label_size, padding=2, rotation=90)
        bars = a2.bar(np.arange(len(low_keys)) + j * width, np.nan_to_num([s[k] for k in low_keys]), width,
                      label=m, color=color)
        a2.bar_label(bars, fmt="%.3f", fontsize=label_size, padding=2, rotation=90)
        cds = [r.results[m].cd for r in ev.records]
        a3.plot(np.arange(len(cds)), cds, marker="o" if len(cds) < 50 else None, lw=1.5, label=m, color=color)
        curves = ev.accumulators[m].mean_curves()
        for c, style in zip(curves, ("-", "--", ":"), strict=True):
            a4.plot(M.PR_THRESHOLDS * 100, c, style, lw=2, color=color)
    a1.set_xticks(np.arange(len(pct_keys)) + width * (len(ev.methods) - 1) / 2, [TITLES[k] for k in pct_keys])
    a1.set_ylabel("% (higher is better)")
    a1.set_title("IoU (global over scans) and precision / recall / F-score (Simpson AUC)")
    a2.set_xticks(np.arange(len(low_keys)) + width * (len(ev.methods) - 1) / 2,
                  ["CD (m)", "JSD 3D", "JSD BEV"])
    a2.set_title("Chamfer distance and Jensen-Shannon distances (lower is better)")
    a3.xaxis.set_major_locator(MaxNLocator(integer=True))
    a3.set_xlabel("scan (position in the run)")
    a3.set_ylabel("Chamfer distance (m)")
    a3.set_title("per-scan Chamfer distance (lower is better)")
    a4.set_xlabel("distance threshold tau (cm)")
    a4.set_ylabel("%")
    a4.set_title("precision / recall / F-score against tau, mean over scans")
    methods = [Line2D([], [], color=f"C{j}", lw=6, label=m) for j, m in enumerate(ev.methods)]
    styles = [Line2D([], [], color="k", ls=ls, lw=2, label=n)
              for ls, n in (("-", "precision"), ("--", "recall"), (":", "F-score"))]
    fig.legend(handles=methods, loc="outside upper center", ncols=len(methods),
               title=f"evaluation over {len(ev.records)} scans; colour = method", title_fontsize=13)
    a4.legend(handles=styles, loc="lower right", title="curve")
    for ax in (a1, a2, a3, a4):
        ax.grid(alpha=0.3)
        ax.margins(y=0.15)
    return fig


# ------------------------------------------------------------------------------------------------------ writing


@contextlib.contextmanager
def atomic_dir(out: Path) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it replaces ``out`` (nothing half-written is left behind)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = out.with_name(f".{out.name}.old{os.getpid()}")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def _scan_rows(ev: Evaluation) -> list[dict[str, Any]]:
    rows = []
    for rec in ev.records:
        for m, r in rec.results.items():
            rows.append({"seq": rec.seq, "index": rec.index, "method": m, **r.row()})
    return rows


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    fields: list[str] = []
    for row in rows:
        fields += [k for k in row if k not in fields]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for row in rows:
            w.writerow({k: (repr(float(v)) if isinstance(v, (float, np.floating)) else v) for k, v in row.items()})


def comparison_rows(summary: Mapping[str, Mapping[str, float]]) -> list[list[str]]:
    """Rows ``[metric, unit, value per method..., (delta, better)]``; the delta is model minus first baseline."""
    methods = list(summary)
    rows = []
    for k in M.METRIC_KEYS:
        row = [TITLES[k], metric_unit(k), *(format_value(k, summary[m][k]) for m in methods)]
        if len(methods) > 1:
            a, b = float(summary[methods[0]][k]), float(summary[methods[1]][k])
            scale = 100 if k.startswith("iou_") else 1
            row.append(f"{scale * (a - b):+.4g}" if np.isfinite(a - b) else "nan")
            row.append(methods[0] if better(k, a, b) else methods[1] if better(k, b, a) else "tie")
        rows.append(row)
    return rows


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def write_report(ev: Evaluation, out_dir: Path, config: EvaluateConfig) -> dict[str, Path]:
    """Write the report files into ``out_dir``; returns their paths by kind."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summ = ev.summary()
    config = config.model_copy(update={"n_scans": len(ev.records),
                                       "created": config.created or datetime.now(timezone.utc).isoformat()})
    paths = {k: out_dir / n for k, n in (("markdown", "report.md"), ("scans_csv", "scans.csv"),
                                         ("dataset_csv", "dataset.csv"), ("json", "metrics.json"),
                                         ("summary_png", "summary.png"), ("config", "config.json"))}
    paths["config"].write_text(config.model_dump_json(indent=2) + "\n")
    scan_rows = _scan_rows(ev)
    _write_csv(paths["scans_csv"], scan_rows)
    ds_rows = []
    for m, s in summ.items():
        row = {"method": m, **{k: v for k, v in s.items() if k != "counts"}}
        for v, c in s["counts"].items():
            row.update({f"tp_{v}": c["tp"], f"fp_{v}": c["fp"], f"fn_{v}": c["fn"]})
        ds_rows.append(row)
    _write_csv(paths["dataset_csv"], ds_rows)
    doc = {"run": config.run, "config": config.model_dump(), "metric_keys": list(M.METRIC_KEYS),
           "units": {k: metric_unit(k) if not k.startswith("iou_") else "fraction" for k in M.METRIC_KEYS},
           "dataset": summ,
           "scans": [{"seq": r.seq, "index": r.index, "image": r.image,
                      **{m: res.row() for m, res in r.results.items()}} for r in ev.records]}
    paths["json"].write_text(json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    draw_summary(ev, paths["summary_png"])
    paths["markdown"].write_text(_markdown(ev, summ, config))
    return paths


def _markdown(ev: Evaluation, summ: Mapping[str, Mapping], config: EvaluateConfig) -> str:
    methods = ev.methods
    header = ["metric", "unit", *methods]
    if len(methods) > 1:
        header += [f"{methods[0]} - {methods[1]}", "better"]
    parts = [
        f"# Evaluation of run `{config.run}`",
        "",
        f"- store: `{config.store}`",
        f"- scans: {len(ev.records)}; methods: {', '.join(methods)}; lidpm {config.version}; {config.created}",
        f"- protocol (LiDiff `eval_path.py`): GT = map within {config.max_range:g} m of the pose, in the scan frame, "
        f"{M.GT_Z_MIN:g} < z < {M.GT_Z_MAX:g}, inside the {M.VIEWPOINT_VOXEL:g} m viewpoint voxels of the raw "
        f"scan (d < {config.max_range:g}); predictions cropped to d < {config.max_range:g} m.",
    ]
    if "fused" in methods:
        parts.append("- baseline `fused`: the fused scene of the run (the whole raw scan plus the completed points "
                     "where it saw nothing), the default source of `complete --resample`.")
    if "scan" in methods:
        parts.append("- baseline `scan`: the whole raw scan within the model's input range: what a user has "
                     "without any model.")
    if "input" in methods:
        n_in = f"{config.n_cond:,}-point" if config.n_cond else "18K"
        parts.append(f"- baseline `input`: the {n_in} FPS of the input scan the model was conditioned on, repeated "
                     f"{K_DUPLICATION}x, scored the same way (duplicates change none of the metrics; it is what the "
                     "model starts from).")
    parts += [
        "- CD: mean over scans (std below); JSD: mean over scans of the JS distance (natural log) of 0.5 m "
        "histograms; IoU: global TP/(TP+FP+FN) over all scans (shown x100); P/R/F: Simpson AUC over "
        "tau = 5..10 cm of the curves averaged over scans.",
        "",
        "## Dataset metrics",
        "",
        _md_table(header, comparison_rows(summ)),
        "",
        "CD std (m): " + ", ".join(f"{m} {format_value('cd', summ[m]['cd_std'])}" for m in methods)
        + "; scans with undefined CD/JSD/P/R/F (empty prediction or GT): "
        + ", ".join(f"{m} {summ[m]['n_undefined']}" for m in methods),
        "",
        "![summary](summary.png)",
        "",
        "## Per-scan metrics",
        "",
    ]
    rows = []
    for rec in ev.records[:MAX_MARKDOWN_ROWS]:
        for m, r in rec.results.items():
            met = r.metrics()
            rows.append([rec.seq, f"{rec.index:06d}", m, str(r.n_pred), str(r.n_gt),
                         *(format_value(k, met[k]) for k in M.METRIC_KEYS)])
    parts.append(_md_table(["seq", "scan", "method", "points", "GT points", *(TITLES[k] for k in M.METRIC_KEYS)],
                           rows))
    if len(ev.records) > MAX_MARKDOWN_ROWS:
        parts.append(f"\n(first {MAX_MARKDOWN_ROWS} of {len(ev.records)} scans; all of them in `scans.csv`)")
    imaged = [r for r in ev.records if r.image]
    if imaged:
        parts += ["", "## Pictures (BEV: GT, prediction, error per method; grey TP, red FP, blue FN)", ""]
        parts += [f"### {r.seq}/{r.index:06d}\n\n![{r.seq}/{r.index:06d}]({r.image})\n" for r in imaged]
    return "\n".join(parts) + "\n"


def evaluate_store(store: str | Path, run: str, baselines: Sequence[str] = (), out: str | Path | None = None, *,
                   max_range: float = 50.0, max_images: int = 50, n_scans: int | None = None,
                   on_scan: Callable[[int, int], None] | None = None, stage: str = "final",
                   storage_options: dict | None = None) -> Evaluation:
    """Score the completion run ``run`` of a store (and ``baselines``) by LiDiff's protocol; with ``out``, the
    report is written there (atomically). ``on_scan(done, total)`` reports progress. ``stage``: the run's
    ``final`` cloud (refined when the run was refined), its ``diffusion`` output or its ``refined`` cloud."""
    from lidpm_data.errors import DataError
    from lidpm_data.storage import display_url
    from lidpm_data.store import open_store
    from pipelines import __version__

    st = open_store(store, **({"storage_options": storage_options} if storage_options else {}))
    store = display_url(str(store)) if "://" in str(store) else store  # a URL without credentials
    keys = list(st.run_keys(run))
    if not keys:
        raise DataError(store, f"run {run!r} holds no completed scans (runs: {', '.join(st.run_names()) or 'none'})")
    if n_scans is not None:
        keys = keys[:n_scans]
    baselines = resolve_baselines(baselines)
    methods = [MODEL, *baselines]
    n_cond = st.run_config(run).get("n_cond")
    min_range = float(st.run_config(run).get("min_range", 3.5))
    config = EvaluateConfig(version=__version__, store=str(store), run=run, baselines=list(baselines),
                            max_range=max_range, max_images=max_images, n_cond=n_cond, stage=stage)
    picks = pick_image_scans(len(keys), max_images)
    done = 0

    def tick(_i, _r) -> None:
        nonlocal done
        done += 1
        if on_scan is not None:
            on_scan(done, len(keys))

    cases = store_cases(st, run, keys, baselines, max_range, n_cond, min_range, stage)
    if out is None:
        return run_evaluation(cases, methods, None, set(), on_scan=tick)
    with atomic_dir(Path(out)) as tmp:
        ev = run_evaluation(cases, methods, tmp / "images", picks, on_scan=tick)
        write_report(ev, tmp, config)
    return ev
