"""Classifier two-sample tests (C2ST): can a classifier tell the rows of one feature set from another's?

A test draws the same number of rows from both sets (at most `cap` each, chosen by `seed`), labels them by
set and reports the out-of-fold balanced accuracy of a stratified k-fold cross-validation: 0.5 means the
classifier cannot tell the sets apart, 1.0 that it tells every row. Rows of one group (a real drive, whose
overlapping windows and map are near copies of each other) stay in one fold. Two classifier families judge
every test, so that a generator is not tuned to one family's blind spots:

- `boosting`: scikit-learn's HistGradientBoostingClassifier (at most 100 trees of 31 leaves, 64 bins per
  feature, early stopping on a tenth of the training rows). Each fold's features are first cut into 64
  quantile bins of its training rows (`quantise`): the classifier then bins them itself without the class
  weights, whose weighted binning (one Python percentile per bin edge and feature) took 80 % of a fit;
- `logistic`: a LogisticRegression on standardised features.

The headline `accuracy` of a test is the higher of the two, `se` its binomial standard error over the rows
tested (the precision of the count; the drive-to-drive scatter is larger, which the real halves' reference
shows). Every fit of every test of a `breakdown` runs in one pool of `jobs` processes; everything is
deterministic for a seed, whatever the number of processes. Features are built by `synthtraj.reports.compare`
(trajectory kinematics, map label shares); this module only turns feature matrices into accuracies.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

FAMILIES = ("boosting", "logistic")
BINS = 64  # quantile bins per feature of the boosting family


def classifier(family: str, seed: int):
    """A fresh, unfitted classifier of a family ("boosting" | "logistic"). Classes are weighted to balance:
    folds that keep drives whole hold unequal counts, and a classifier leaning to the larger class in training
    would score below 0.5 on sets it cannot tell apart."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if family == "boosting":
        return HistGradientBoostingClassifier(max_bins=BINS, early_stopping=True, validation_fraction=0.1,
                                              n_iter_no_change=10, class_weight="balanced", random_state=seed)
    if family == "logistic":
        return make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, class_weight="balanced"))
    raise ValueError(f"unknown classifier family {family!r}")


def quantise(x: np.ndarray, train: np.ndarray, bins: int = BINS) -> np.ndarray:
    """x (n, d) -> (n, d) uint8: each value's bin among `bins` quantile bins of its column over the rows
    `train` (a monotone map per column, which trees are blind to, with at most `bins` values)."""
    edges = np.quantile(x[train], np.linspace(0.0, 1.0, bins + 1)[1:-1], axis=0)  # (bins - 1, d)
    codes = [np.searchsorted(edges[:, j], x[:, j]) for j in range(x.shape[1])]  # one column at a time
    return np.stack(codes, axis=1).astype(np.uint8)


def draw(n_a: int, n_b: int, cap: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Equal-count row subsets of two sets of n_a and n_b rows: min(n_a, n_b, cap) sorted indices of each,
    drawn without replacement by `seed`."""
    n = min(n_a, n_b, cap)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_a, n, replace=False)), np.sort(rng.choice(n_b, n, replace=False))


def _fold(family: str, seed: int, x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray
          ) -> np.ndarray:
    """Predictions for the rows `test` of a classifier of `family` fitted on the rows `train`."""
    from threadpoolctl import threadpool_limits

    if len(np.unique(y[train])) < 2:  # every group of one side in this fold: nothing to learn
        return np.full(len(test), y[train][0])
    model = classifier(family, seed)
    if family == "boosting":
        x = quantise(x, train)
    # One thread (parallel folds run in processes instead: OpenMP threads that wait on each other crawl on a
    # shared machine); lbfgs may not converge on separable sets, where the accuracy is what counts.
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore")
        model.fit(x[train], y[train])
    return model.predict(x[test])


@dataclass
class Prepared:
    """A test ready to fit: rows x (2n, d) of a then b, labels y (2n,) 0/1, its folds' (train, test) rows."""

    n: int
    x: np.ndarray
    y: np.ndarray
    splits: list[tuple[np.ndarray, np.ndarray]]


def prepare(a: np.ndarray, b: np.ndarray, folds: int, seed: int, groups: np.ndarray | None = None
            ) -> Prepared:
    """The rows of a (n, d) and b (m, d) with their stratified group k-fold splits by `seed`; groups (n + m,)
    int, the rows of a then b: rows of one group (a drive) stay in one fold (None: each row its own group)."""
    from sklearn.model_selection import StratifiedGroupKFold

    x = np.concatenate([a, b]).astype(np.float64)
    y = np.concatenate([np.zeros(len(a), np.int64), np.ones(len(b), np.int64)])
    groups = np.arange(len(y)) if groups is None else groups
    splits = list(StratifiedGroupKFold(folds, shuffle=True, random_state=seed).split(x, y, groups))
    return Prepared(min(len(a), len(b)), x, y, splits)


def run(tests: list[Prepared], seed: int, jobs: int = 1) -> list[dict[str, float]]:
    """Every fold of every family of every test on one pool of `jobs` processes: per test {family: out-of-fold
    balanced accuracy, "se": the binomial standard error of the higher, "accuracy": the higher}."""
    from joblib import Parallel, delayed

    tasks = [(f, seed, t.x, t.y, train, test) for t in tests for f in FAMILIES for train, test in t.splits]
    preds = iter(Parallel(n_jobs=max(1, min(jobs, len(tasks))))(delayed(_fold)(*task) for task in tasks))
    out = []
    for t in tests:
        scores = {}
        for family in FAMILIES:
            pred = np.empty_like(t.y)
            for _, test in t.splits:
                pred[test] = next(preds)
            recall = np.array([np.mean(pred[t.y == c] == c) for c in (0, 1)])  # per class
            se = 0.5 * np.sqrt(np.sum(recall * (1 - recall) / np.bincount(t.y, minlength=2)))
            scores[family] = (float(recall.mean()), float(se))
        best = max(FAMILIES, key=lambda f: scores[f][0])
        out.append({f: scores[f][0] for f in FAMILIES} | {"accuracy": scores[best][0], "se": scores[best][1]})
    return out


def accuracies(a: np.ndarray, b: np.ndarray, folds: int, seed: int, groups: np.ndarray | None = None,
               jobs: int = 1) -> dict[str, float]:
    """Out-of-fold balanced accuracy of each family telling rows of a (n, d) from rows of b (m, d), by
    stratified k-fold (groups as in `prepare`) on `jobs` processes (the same result for any number)."""
    r = run([prepare(a, b, folds, seed, groups)], seed, jobs)[0]
    return {f: r[f] for f in FAMILIES}


def _draw_test(a: np.ndarray, b: np.ndarray, cap: int, folds: int, seed: int, least: int,
               groups_a: np.ndarray | None, groups_b: np.ndarray | None) -> tuple[int, Prepared | None]:
    """(rows per side, the prepared test, None where too few rows or groups): see `two_sample`."""
    ia, ib = draw(len(a), len(b), cap, seed)
    ga = np.arange(len(a)) if groups_a is None else np.asarray(groups_a)
    gb = np.arange(len(b)) if groups_b is None else np.asarray(groups_b)
    groups = np.concatenate([ga[ia] * 2, gb[ib] * 2 + 1])  # even: a's groups, odd: b's
    if len(ia) < max(least, 2 * folds) or len(np.unique(groups)) < folds:
        return len(ia), None
    return len(ia), prepare(a[ia], b[ib], folds, seed, groups)


NONE = dict.fromkeys(FAMILIES) | {"accuracy": None, "se": None}  # a test with too few rows


def two_sample(a: np.ndarray, b: np.ndarray, cap: int, folds: int, seed: int, least: int,
               groups_a: np.ndarray | None = None, groups_b: np.ndarray | None = None, jobs: int = 1) -> dict:
    """One C2ST of feature sets a (n, d) and b (m, d), rows grouped by groups_a (n,) and groups_b (m,) int
    (None: a group per row; a's and b's groups are told apart), on `jobs` processes: {"n": rows per side, one
    accuracy per family, "accuracy": the highest, "se": its standard error}; accuracies None when a side has
    fewer than `least` (and 2 * folds) rows or there are fewer groups than folds."""
    n, test = _draw_test(a, b, cap, folds, seed, least, groups_a, groups_b)
    return {"n": n} | (NONE if test is None else run([test], seed, jobs)[0])


def breakdown(a: np.ndarray, b: np.ndarray, halves: tuple[np.ndarray, np.ndarray], a_bin: np.ndarray,
              b_bin: np.ndarray, bins: list[str], groups: dict[str, np.ndarray], cap: int, folds: int,
              seed: int, least: int, drives: np.ndarray | None = None, jobs: int = 1,
              note: Callable[[str], None] | None = None) -> dict:
    """The C2ST of a (real) against b (synthetic) with its reference and breakdowns, every fit in one pool.

    halves: the two real halves as row masks of a (n,) bool, the reference test; a_bin (n,) and b_bin (m,):
    each row's bin index into `bins` (-1: none); groups: feature group name -> its columns; drives (n,) int:
    the drive of each row of a (rows of a drive stay in one fold; None: none); cap, folds, seed, least, jobs
    as in `two_sample`; note: called with a line saying how many fits run. Returns {"test", "reference",
    "bins": [{"bin", "test", "reference"}], "groups": [{"group", "test"}]}, each test as `two_sample`'s."""
    h1, h2 = halves
    drives = np.arange(len(a)) if drives is None else drives

    def test(rows_a: np.ndarray, rows_b: np.ndarray, cols: np.ndarray | slice = slice(None)):
        return _draw_test(a[rows_a][:, cols], b[rows_b][:, cols], cap, folds, seed, least, drives[rows_a],
                          None)

    def reference(rows: np.ndarray):
        return _draw_test(a[rows & h1], a[rows & h2], cap, folds, seed, least, drives[rows & h1],
                          drives[rows & h2])

    every_a, every_b = np.ones(len(a), bool), np.ones(len(b), bool)
    drawn = [test(every_a, every_b), reference(every_a)]
    for k in range(len(bins)):
        drawn += [test(a_bin == k, b_bin == k), reference(a_bin == k)]
    drawn += [test(every_a, every_b, cols) for cols in groups.values()]
    ready = [t for _, t in drawn if t is not None]
    if note is not None:
        fits = sum(len(t.splits) for t in ready) * len(FAMILIES)
        note(f"{len(ready)} tests, {fits} classifier fits on {jobs} processes")
    scores = iter(run(ready, seed, jobs))
    res = [{"n": n} | (NONE if t is None else next(scores)) for n, t in drawn]
    out = {"test": res[0], "reference": res[1]}
    out["bins"] = [{"bin": name, "test": res[2 + 2 * k], "reference": res[3 + 2 * k]}
                   for k, name in enumerate(bins)]
    out["groups"] = [{"group": name, "test": r} for name, r in zip(groups, res[2 + 2 * len(bins) :])]
    return out
