"""Evaluation summary of a whole cohort: ``results/evaluation/summary.json`` and ``summary.md``.

Written when ground truth exists (annotations, EM tracks, synthetic poses), from the per-video
``evaluation/{video}.json`` files, the query videos' poses against their synthetic ground
truth (pooled frame by frame, so the median and p90 are over all frames rather than averages of
per-video figures) and each phantom's ``accuracy.json``.

``summary.json``::

    {"classification": {"n_calyces", "n_correct", "accuracy", "ci95", "vs_thd",
                        "cross_validated": thresholds.json's accuracy | null,
                        "errors": [{"video_id", "calyx_id", "intent", ...}]} | null,
     "query_pose_error_mm": {"mean", "median", "p90", "n_frames", "n_gross"} | null,
     "em_query_pose_error_mm": {"mean", "std", "n_frames"} | null,
     "localized_fraction": float,
     "reference": {phantom_id: accuracy.json}}

``ci95`` is the Wilson score interval of the pooled calyx accuracy. ``summary.md`` puts our
figures beside the paper's Tables 1 (reference reconstruction vs CT) and 2 (pose error of the
expert recordings against EM).
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np

from .io import atomic_path, atomic_write_json

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "summary_main", "markdown", "summarize", "wilson_ci95"]

logger = logging.getLogger(__name__)

# The paper's Table 1 (phantoms 1-4): mean +- sd Euclidean distance (mm), 99 % Hausdorff (mm),
# coverage (%), projection error (px); Table 2: EM position error mean +- sd (mm) of the
# EM-tracked reference video and of the EM-tracked query video.
PAPER_TABLE1 = [("1", 1.0, 1.8, 6.1, 58.19, 1.19), ("2", 1.7, 1.8, 4.8, 43.17, 1.14),
                ("3", 1.1, 1.9, 6.2, 63.76, 1.32), ("4", 1.4, 1.6, 5.3, 66.30, 1.26)]
PAPER_TABLE2 = [("1", 2.7, 2.0, 2.6, 1.6), ("2", 2.9, 1.7, 3.5, 1.9), ("3", 3.3, 1.7, 3.8, 1.7),
                ("4", 3.0, 1.7, 3.2, 2.00)]
PAPER_CLASSIFICATION = (69, 74)


def wilson_ci95(k: int, n: int) -> list[float]:
    """Wilson score 95 % interval of a proportion k/n; [0, 1] when n is 0."""
    if n == 0:
        return [0.0, 1.0]
    z = 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


def _pooled_mean_std(parts: list[tuple[float, float, int]]) -> dict | None:
    """Pooled mean and sd of groups given as (mean, sd, n)."""
    parts = [p for p in parts if p[2] > 0]
    if not parts:
        return None
    n = sum(p[2] for p in parts)
    mean = sum(m * k for m, _, k in parts) / n
    var = sum(k * (s * s + (m - mean) ** 2) for m, s, k in parts) / n
    return {"mean": mean, "std": math.sqrt(var), "n_frames": n}


def summarize(evaluations: dict[str, dict], *, gt_errors: dict[str, np.ndarray] | None = None,
              accuracy: dict[str, dict] | None = None, vs_thd=None,
              thresholds: dict | None = None, gross_mm: float = 10.0) -> dict:
    """The summary dict (see the module docstring).

    Parameters
    ----------
    evaluations : dict video_id -> evaluation JSON dict
    gt_errors : dict video_id -> (n,) float, optional
        Camera-centre errors (mm) of each query video's localized frames against ground truth.
    accuracy : dict phantom_id -> accuracy JSON dict, optional
    vs_thd : float or "auto", optional
        The threshold the visitation stage used.
    thresholds : dict, optional
        ``thresholds.json`` (when ``vs_thd`` is auto).
    gross_mm : float
        An error above this counts as gross.
    """
    out: dict = {"classification": None, "query_pose_error_mm": None,
                 "em_query_pose_error_mm": None, "localized_fraction": None,
                 "reference": dict(sorted((accuracy or {}).items()))}
    calyces = [dict(c, video_id=v) for v, e in sorted(evaluations.items())
               if e.get("classification") for c in e["classification"]["calyces"]]
    if calyces:
        k = sum(c["correct"] for c in calyces)
        out["classification"] = {
            "n_calyces": len(calyces), "n_correct": k, "accuracy": k / len(calyces),
            "ci95": wilson_ci95(k, len(calyces)),
            "vs_thd": thresholds["vs_thd"] if thresholds else vs_thd,
            "cross_validated": ({"accuracy": thresholds["accuracy"],
                                 "vs_thd_sd": thresholds["vs_thd_sd"]} if thresholds else None),
            "errors": [c for c in calyces if not c["correct"]]}
    errs = [np.asarray(e, float) for e in (gt_errors or {}).values() if len(e)]
    if errs:
        e = np.concatenate(errs)
        out["query_pose_error_mm"] = {"mean": float(e.mean()), "median": float(np.median(e)),
                                      "p90": float(np.percentile(e, 90)), "n_frames": len(e),
                                      "n_gross": int((e > gross_mm).sum()), "gross_mm": gross_mm}
    out["em_query_pose_error_mm"] = _pooled_mean_std(
        [(e["em"]["mean_mm"], e["em"]["std_mm"], int(e["em"]["n_targets"]))
         for e in evaluations.values() if e.get("em")])
    n = sum(int(e["n_frames"]) for e in evaluations.values())
    if n:
        out["localized_fraction"] = sum(e["localized_fraction"] * int(e["n_frames"])
                                        for e in evaluations.values()) / n
    return out


def _pm(mean, std) -> str:
    return "–" if mean is None else f"{mean:.2f} ± {std:.2f}"


def markdown(summary: dict, em_by_phantom: dict[str, dict] | None = None) -> str:
    """Our figures beside the paper's Tables 1-2 and its classification accuracy."""
    ref = summary["reference"]
    lines = ["# Evaluation summary", "",
             "## Table 1 — reference reconstruction vs CT", "",
             "| | phantom | mean distance (mm) | 99 % Hausdorff (mm) | coverage 1 mm (%) | "
             "reprojection (px) |", "|---|---|---|---|---|---|"]
    for pid, m, s, h, c, r in PAPER_TABLE1:
        lines.append(f"| paper | {pid} | {m:.1f} ± {s:.1f} | {h:.1f} | {c:.1f} | {r:.2f} |")
    for pid, a in ref.items():
        lines.append(f"| calyxcheck | {pid} | {_pm(a.get('chamfer_mean_mm'), a.get('chamfer_std_mm'))} "
                     f"| {a.get('hausdorff99_mm', float('nan')):.2f} "
                     f"| {100 * a.get('coverage_1mm', float('nan')):.1f} "
                     f"| {a.get('reprojection_px', float('nan')):.2f} |")
    lines += ["", "## Table 2 — position error of the expert recordings against EM (mm)", "",
              "| | phantom | reference video | query video |", "|---|---|---|---|"]
    for pid, rm, rs, qm, qs in PAPER_TABLE2:
        lines.append(f"| paper | {pid} | {rm:.1f} ± {rs:.1f} | {qm:.1f} ± {qs:.1f} |")
    for pid, a in ref.items():
        q = (em_by_phantom or {}).get(pid) or {}
        lines.append(f"| calyxcheck | {pid} | {_pm(a.get('em_pose_error_mean_mm'), a.get('em_pose_error_std_mm'))} "
                     f"| {_pm(q.get('mean'), q.get('std'))} |")
    lines += ["", "## Calyx classification", "", "| | correct | accuracy | 95 % CI |",
              "|---|---|---|---|",
              f"| paper | {PAPER_CLASSIFICATION[0]}/{PAPER_CLASSIFICATION[1]} | "
              "92.8 % (as reported) | – |"]
    cls = summary["classification"]
    if cls:
        lo, hi = cls["ci95"]
        lines.append(f"| calyxcheck | {cls['n_correct']}/{cls['n_calyces']} | "
                     f"{100 * cls['accuracy']:.1f} % | {100 * lo:.1f}–{100 * hi:.1f} % |")
    q = summary["query_pose_error_mm"]
    if q:
        lines += ["", f"Query pose error against ground truth over {q['n_frames']} frames: mean "
                      f"{q['mean']:.2f} mm, median {q['median']:.2f} mm, p90 {q['p90']:.2f} mm, "
                      f"{q['n_gross']} above {q['gross_mm']:g} mm."]
    if summary["localized_fraction"] is not None:
        lines.append(f"Localized fraction of all query frames: "
                     f"{100 * summary['localized_fraction']:.1f} %.")
    return "\n".join(lines) + "\n"


def summary_main(evaluation_jsons: dict[str, str | os.PathLike], out_json: str | os.PathLike,
                 out_md: str | os.PathLike, *, phantom_of: dict[str, str],
                 accuracy_jsons: dict[str, str | os.PathLike] | None = None,
                 gt_poses: dict[str, tuple[str, str]] | None = None, vs_thd=None,
                 thresholds_json: str | os.PathLike | None = None) -> dict:
    """Workflow entry (rule ``summary``).

    Parameters
    ----------
    evaluation_jsons : dict video_id -> path
    out_json, out_md : path-like
    phantom_of : dict video_id -> phantom_id
    accuracy_jsons : dict phantom_id -> path, optional
    gt_poses : dict video_id -> (poses parquet, ground-truth poses parquet), optional
    vs_thd : float or "auto"
    thresholds_json : path-like, optional
    """
    import pyarrow.parquet as pq

    from .evaluation import ground_truth_errors

    evaluations = {v: json.loads(Path(p).read_text()) for v, p in evaluation_jsons.items()}
    accuracy = {ph: json.loads(Path(p).read_text()) for ph, p in (accuracy_jsons or {}).items()}
    gt_errors = {v: ground_truth_errors(pq.read_table(pp), gp)
                 for v, (pp, gp) in (gt_poses or {}).items()}
    thresholds = json.loads(Path(thresholds_json).read_text()) if thresholds_json else None
    summary = summarize(evaluations, gt_errors=gt_errors, accuracy=accuracy, vs_thd=vs_thd,
                        thresholds=thresholds)
    em_by_phantom = {}
    for ph in sorted(set(phantom_of.values())):
        em_by_phantom[ph] = _pooled_mean_std(
            [(e["em"]["mean_mm"], e["em"]["std_mm"], int(e["em"]["n_targets"]))
             for v, e in evaluations.items() if phantom_of.get(v) == ph and e.get("em")])
    summary["em_query_pose_error_mm_by_phantom"] = em_by_phantom
    atomic_write_json(out_json, summary)
    with atomic_path(out_md) as tmp:
        tmp.write_text(markdown(summary, em_by_phantom))
    cls = summary["classification"]
    logger.info("wrote %s and %s%s", out_json, out_md,
                f": {cls['n_correct']}/{cls['n_calyces']} calyces correct" if cls else "")
    return summary
