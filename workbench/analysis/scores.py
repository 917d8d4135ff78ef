"""Each score of a hypothesis alone, and their combination, as a forecast of which hypothesis is best.

A run's hypotheses.parquet keeps apart the network's own weight (network_weight), the depth check's
fractions (depth_agree / depth_violate), the appearance check's correlation (appearance_score) and
the weight the back ends used (weight: the combination). Each becomes weights over a set's N
hypotheses: the network's as it is; the depth and the appearance score through the softmax of the
coefficient the weights file fitted for it on renders (`workbench.frontends.mhpe.calibration`;
1 where the run has none, said as `coefficient: "none fitted"`). Per score: how often its top is the
best hypothesis, the log loss and ECE of the best (`workbench.core.uncertainty.reliability`), and
the top hypothesis's ADD / ADD(-S) AUC beside the best of N's, overall and per class.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from workbench.core.layout import APPEARANCE_COLUMN, DEPTH_COLUMNS, NETWORK_WEIGHT_COLUMN
from workbench.core.metrics import auc
from workbench.core.uncertainty import appearance_feature, reliability, softmax

SCORES = ("network", "depth", "appearance", "combined")


def _column(full: pl.DataFrame, col: str, S: int, n: int) -> np.ndarray | None:
    if col not in full.columns or full[col].null_count() == full.height:
        return None
    return full[col].cast(pl.Float64).fill_null(float("nan")).to_numpy().reshape(S, n)


def score_weights(full: pl.DataFrame, S: int, n: int, calibration: dict | None) -> dict[str, tuple[np.ndarray, str]]:
    """{score: ((S, N) weights, how its coefficient was chosen)} for the scores the table has."""
    cal = calibration or {}
    out: dict[str, tuple[np.ndarray, str]] = {}
    net = _column(full, NETWORK_WEIGHT_COLUMN, S, n)
    if net is not None and np.isfinite(net).all():
        out["network"] = (net / net.sum(axis=1, keepdims=True), "the network's own")
    agree, violate = _column(full, DEPTH_COLUMNS[0], S, n), _column(full, DEPTH_COLUMNS[2], S, n)
    if agree is not None and violate is not None and np.isfinite(agree).all() and np.isfinite(violate).all():
        c = cal.get("weights")
        a, v = (c["agree"], c["violate"]) if c else (1.0, 1.0)
        out["depth"] = (softmax(a * agree - v * violate), "fitted on renders" if c else "none fitted")
    app = _column(full, APPEARANCE_COLUMN, S, n)
    if app is not None:
        c = cal.get("weights_with_appearance")
        k = c["appearance"] if c else 1.0
        out["appearance"] = (softmax(k * appearance_feature(app)), "fitted on renders" if c else "none fitted")
    out["combined"] = (full["weight"].to_numpy().reshape(S, n), "the back ends' weight")
    return out


def _summary(w: np.ndarray, best: np.ndarray, add: np.ndarray, add_s: np.ndarray, threshold: float) -> dict:
    r = reliability(w, best)
    top = w.argmax(axis=1)
    rows = np.arange(len(best))
    return {
        "sets": r["sets"],
        "top_is_best": r["top_is_best"],
        "log_loss": r["log_loss"],
        "ece": r["ece"],
        "top_add_auc": auc(add[rows, top], threshold),
        "top_add_s_auc": auc(add_s[rows, top], threshold),
        "best_of_n_add_auc": auc(add.min(axis=1), threshold),
        "best_of_n_add_s_auc": auc(add_s.min(axis=1), threshold),
    }


def by_score(
    full: pl.DataFrame,
    S: int,
    n: int,
    obj: np.ndarray,
    best: np.ndarray,
    add: np.ndarray,
    add_s: np.ndarray,
    threshold: float,
    calibration: dict | None,
) -> dict:
    """{score: {"coefficient", "all": {...}, "by_class": {class: {...}}}} (see the module docstring)."""
    out = {}
    for name, (w, how) in score_weights(full, S, n, calibration).items():
        classes = {c: _summary(w[obj == c], best[obj == c], add[obj == c], add_s[obj == c], threshold) for c in sorted(set(obj))}
        out[name] = {"coefficient": how, "all": _summary(w, best, add, add_s, threshold), "by_class": classes}
    return out


def print_by_score(table: dict, by_class: bool = False) -> None:
    """The scores side by side: top = best, log loss, ECE, top-weight ADD / ADD(-S) AUC (best of N)."""
    print(f"  {'score':<12}{'top=best':>9}{'log loss':>9}{'ECE':>7}{'top ADD':>9}{'top ADD(-S)':>12}   coefficient")
    for name, r in table.items():
        a = r["all"]
        print(
            f"  {name:<12}{100 * a['top_is_best']:>8.1f}%{a['log_loss']:>9.3f}{a['ece']:>7.3f}{a['top_add_auc']:>9.1f}{a['top_add_s_auc']:>12.1f}   {r['coefficient']}"
        )
    if table:
        a = next(iter(table.values()))["all"]
        print(f"  (best of N: ADD {a['best_of_n_add_auc']:.1f}, ADD(-S) {a['best_of_n_add_s_auc']:.1f})")
    if not by_class or not table:
        return
    classes = next(iter(table.values()))["by_class"]
    print(f"  {'class':<24}" + "".join(f"{s + ' top=best':>22}" for s in table) + f"{'best-of-N ADD':>15}")
    for c in classes:
        cells = "".join(f"{100 * table[s]['by_class'][c]['top_is_best']:>21.1f}%" for s in table)
        print(f"  {c:<24}{cells}{classes[c]['best_of_n_add_auc']:>15.1f}")
