"""Threshold calibration: learn the visitation threshold ``VS_thd`` from annotated videos.

The paper's protocol: repeated k-fold cross-validation over the annotated calyces (5 folds x 5
repeats by default, seeded). In each fold the threshold is the midpoint of the mean visitation
score of the calyces annotated *visited* and of those annotated *missed* in the training folds;
the held-out fold is classified with it (by :func:`calyxcheck.visitation.classify`, so in the
dwell-aware, inside and near modes their second rule applies too). Each repeat classifies every
calyx once; its accuracy is one sample, and the accuracy is reported as the mean over repeats
with a 95 % confidence interval (Student t over the repeats). The threshold to use is the mean
over all folds, reported with its standard deviation.

Folds are stratified (each class spread evenly), so every training set holds both classes.

Output ``results/thresholds.json``: ``vs_thd``, ``vs_thd_sd``, ``folds``, ``repeats``,
``seed``, ``n_calyces``, ``n_visited``, ``n_missed``, ``mean_score_visited``,
``mean_score_missed``, ``accuracy`` {``mean``, ``ci95``, ``per_repeat``} in the configured
visitation mode and ``accuracy_paper_mode`` (score only) likewise, and ``videos``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .io import atomic_write_json, merge_conf
from .sheets import read_annotations
from .visitation import classify

__all__ = ["DEFAULT_CONF", "annotated_scores", "cross_validate", "thresholds_main", "stratified_folds"]

logger = logging.getLogger(__name__)

DEFAULT_CONF = {"folds": 5, "repeats": 5, "seed": 0}


def stratified_folds(truth: np.ndarray, folds: int, rng: np.random.Generator) -> np.ndarray:
    """Fold index (0..folds-1) of each sample, each class dealt round-robin after a shuffle.

    Parameters
    ----------
    truth : (n,) bool
    folds : int
    rng : numpy.random.Generator

    Returns
    -------
    (n,) int
    """
    truth = np.asarray(truth, bool)
    fold = np.empty(len(truth), int)
    start = 0
    for cls in (True, False):
        idx = rng.permutation(np.flatnonzero(truth == cls))
        fold[idx] = (start + np.arange(len(idx))) % folds
        start = (start + len(idx)) % folds          # keep the fold sizes balanced overall
    return fold


def _mean_ci95(samples: np.ndarray) -> tuple[float, list[float]]:
    from scipy import stats

    samples = np.asarray(samples, float)
    mean = float(samples.mean())
    if len(samples) < 2 or np.allclose(samples, mean):
        return mean, [mean, mean]
    half = float(stats.t.ppf(0.975, len(samples) - 1) * samples.std(ddof=1) / np.sqrt(len(samples)))
    return mean, [max(0.0, mean - half), min(1.0, mean + half)]


def cross_validate(scores, dwell, truth, *, folds: int = 5, repeats: int = 5, seed: int = 0,
                   visitation_conf: dict | None = None, inside=None, near=None) -> dict:
    """Repeated stratified k-fold calibration of ``vs_thd`` (see the module docstring).

    Parameters
    ----------
    scores : (n,) float
        Visitation scores of the annotated calyces, 0..1.
    dwell : (n,) float
        Their dwell times, s.
    truth : (n,) bool
        Annotated visited.
    folds, repeats, seed : int
    visitation_conf : dict, optional
        The visitation settings (``mode``, ``min_dwell_s``, ``min_inside_s``,
        ``min_near_score``) the held-out folds are classified with; ``vs_thd`` in it is ignored.
    inside : (n,) float, optional
        Their times inside the calyx, s (needed in mode "inside").
    near : (n,) float, optional
        Their near scores, 0..1 (needed in mode "near").

    Returns
    -------
    dict
        The keys of ``thresholds.json`` except ``videos``.
    """
    scores = np.asarray(scores, float)
    dwell = np.asarray(dwell, float)
    inside = None if inside is None else np.asarray(inside, float)
    near = None if near is None else np.asarray(near, float)
    truth = np.asarray(truth, bool)
    n_pos, n_neg = int(truth.sum()), int((~truth).sum())
    if folds < 2 or repeats < 1:
        raise ValueError(f"threshold calibration needs folds >= 2 and repeats >= 1, got "
                         f"{folds} and {repeats}")
    if min(n_pos, n_neg) < 2 or len(truth) < folds:
        raise ValueError(f"threshold calibration needs at least 2 calyces annotated visited and 2 "
                         f"annotated missed, and at least {folds} calyces in all; the annotations "
                         f"have {n_pos} visited and {n_neg} missed")
    conf = dict(visitation_conf or {})
    rng = np.random.default_rng(seed)
    thresholds, acc, acc_paper = [], [], []
    for _ in range(repeats):
        fold = stratified_folds(truth, folds, rng)
        pred = np.zeros(len(truth), bool)
        pred_paper = np.zeros(len(truth), bool)
        for k in range(folds):
            test, train = fold == k, fold != k
            if not test.any():
                continue
            tr_pos, tr_neg = scores[train & truth], scores[train & ~truth]
            thd = 0.5 * (tr_pos.mean() + tr_neg.mean())
            thresholds.append(thd)
            pred[test] = classify(scores[test], dwell[test], {**conf, "vs_thd": thd},
                                  None if inside is None else inside[test],
                                  None if near is None else near[test])
            pred_paper[test] = classify(scores[test], dwell[test],
                                        {**conf, "vs_thd": thd, "mode": "paper"})
        acc.append(float((pred == truth).mean()))
        acc_paper.append(float((pred_paper == truth).mean()))
    thresholds = np.asarray(thresholds)
    mean, ci = _mean_ci95(np.asarray(acc))
    mean_p, ci_p = _mean_ci95(np.asarray(acc_paper))
    return {"vs_thd": float(thresholds.mean()), "vs_thd_sd": float(thresholds.std(ddof=1))
            if len(thresholds) > 1 else 0.0,
            "folds": int(folds), "repeats": int(repeats), "seed": int(seed),
            "n_calyces": len(truth), "n_visited": n_pos, "n_missed": n_neg,
            "mean_score_visited": float(scores[truth].mean()),
            "mean_score_missed": float(scores[~truth].mean()),
            "mode": conf.get("mode"), "min_dwell_s": conf.get("min_dwell_s"),
            "min_inside_s": conf.get("min_inside_s"), "min_near_score": conf.get("min_near_score"),
            "accuracy": {"mean": mean, "ci95": ci, "per_repeat": acc},
            "accuracy_paper_mode": {"mean": mean_p, "ci95": ci_p, "per_repeat": acc_paper}}


def annotated_scores(tables: dict, annotations: str | os.PathLike):
    """Scores, dwell times, times inside, near scores and annotations of every annotated calyx.

    Parameters
    ----------
    tables : dict video_id -> pyarrow.Table
        Visitation tables (``calyx_id``, ``score``, ``dwell_s``, ``inside_s``, ``near_score``)
        of the annotated videos.
    annotations : path-like
        The annotation sheet (``video_id``, ``calyx_label``, ``visited``).

    Returns
    -------
    scores (n,) float, dwell (n,) float, inside (n,) float, near (n,) float, truth (n,) bool
    """
    rows = read_annotations(annotations)
    scores, dwell, inside, near, truth = [], [], [], [], []
    for video, table in tables.items():
        by_calyx = {int(c): row for c, *row in zip(
            table["calyx_id"].to_pylist(), table["score"].to_pylist(),
            table["dwell_s"].to_pylist(), table["inside_s"].to_pylist(),
            table["near_score"].to_pylist())}
        for r in rows:
            if r["video_id"] != video:
                continue
            if r["calyx_id"] not in by_calyx:
                raise ValueError(f"{annotations}: {video} calyx {r['calyx_id']} is not a calyx of "
                                 f"the phantom's CT mesh")
            scores.append(by_calyx[r["calyx_id"]][0])
            dwell.append(by_calyx[r["calyx_id"]][1])
            inside.append(by_calyx[r["calyx_id"]][2])
            near.append(by_calyx[r["calyx_id"]][3])
            truth.append(r["visited"])
    return (np.asarray(scores, float), np.asarray(dwell, float), np.asarray(inside, float),
            np.asarray(near, float), np.asarray(truth, bool))


def thresholds_main(inputs: dict[str, dict], annotations: str | os.PathLike, out_json: str | os.PathLike,
                    visitation_conf: dict | None = None, conf: dict | None = None) -> dict:
    """Workflow entry (rule ``thresholds``): score the annotated videos, cross-validate, write.

    Parameters
    ----------
    inputs : dict video_id -> {"visibility", "poses", "calyces"}
        Paths of the annotated query videos' visibility and poses parquet files and their
        phantom's ``calyces.parquet``. The scores are computed here (they do not depend on the
        threshold), so this rule does not wait for the visitation rule it feeds.
    annotations : path-like
    out_json : path-like
    visitation_conf : dict, optional
        Config ``visitation`` (its ``vs_thd`` may be ``"auto"``; it is not used).
    conf : dict, optional
        Overrides of :data:`DEFAULT_CONF`.
    """
    import pyarrow.parquet as pq

    from . import visitation as vis

    conf = merge_conf(DEFAULT_CONF, conf, "thresholds")
    vconf = merge_conf(vis.DEFAULT_CONF, visitation_conf, "visitation")
    vconf["vs_thd"] = 0.5                      # placeholder: scores and dwell do not depend on it
    tables = {}
    for video, paths in sorted(inputs.items()):
        tables[video] = vis.visitation_table(pq.read_table(paths["visibility"]),
                                             pq.read_table(paths["poses"]),
                                             pq.read_table(paths["calyces"]), video, vconf)
    scores, dwell, inside, near, truth = annotated_scores(tables, annotations)
    if len(truth) == 0:
        raise ValueError(f"{annotations}: no annotated calyx of the query videos "
                         f"({', '.join(sorted(inputs)) or 'none'}); set visitation.vs_thd to a "
                         f"number instead of auto")
    out = cross_validate(scores, dwell, truth, folds=int(conf["folds"]),
                         repeats=int(conf["repeats"]), seed=int(conf["seed"]),
                         visitation_conf=vconf, inside=inside, near=near)
    out["videos"] = sorted(inputs)
    atomic_write_json(out_json, out)
    logger.info("%s: vs_thd %.3f +- %.3f over %d folds x %d repeats of %d calyces; accuracy "
                "%.1f %% (95 %% CI %.1f-%.1f %%)", Path(out_json), out["vs_thd"], out["vs_thd_sd"],
                out["folds"], out["repeats"], out["n_calyces"], 100 * out["accuracy"]["mean"],
                100 * out["accuracy"]["ci95"][0], 100 * out["accuracy"]["ci95"][1])
    return out
