"""Classifier two-sample tests (C2ST): can a classifier tell the rows of one feature set from another's?

A test draws the same number of rows from both sets (at most `cap` each, chosen by `seed`), labels them by
set and reports the out-of-fold balanced accuracy of a stratified k-fold cross-validation: 0.5 means the
classifier cannot tell the sets apart, 1.0 that it tells every row. Rows of one group (a real drive, whose
overlapping windows and map are near copies of each other) stay in one fold. Two classifier families judge
every test, so that a generator is not tuned to one family's blind spots:

- `boosting`: scikit-learn's HistGradientBoostingClassifier (100 trees of 31 leaves, 64 bins per feature: a
  third faster than 255 and as accurate on compare's features; no early stopping);
- `logistic`: a LogisticRegression on standardised features.

The headline `accuracy` of a test is the higher of the two. Everything is deterministic for a seed.
Features are built by `synthtraj.compare` (trajectory kinematics, map label shares); this module only turns
feature matrices into accuracies.
"""

from __future__ import annotations

import warnings

import numpy as np

FAMILIES = ("boosting", "logistic")


def classifier(family: str, seed: int):
    """A fresh, unfitted classifier of a family ("boosting" | "logistic"). Classes are weighted to balance:
    folds that keep drives whole hold unequal counts, and a classifier leaning to the larger class in training
    would score below 0.5 on sets it cannot tell apart."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if family == "boosting":
        return HistGradientBoostingClassifier(max_bins=64, early_stopping=False, class_weight="balanced",
                                              random_state=seed)
    if family == "logistic":
        return make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, class_weight="balanced"))
    raise ValueError(f"unknown classifier family {family!r}")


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
    # One thread (parallel folds run in processes instead: OpenMP threads that wait on each other crawl on a
    # shared machine); lbfgs may not converge on separable sets, where the accuracy is what counts.
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore")
        model.fit(x[train], y[train])
    return model.predict(x[test])


def accuracies(a: np.ndarray, b: np.ndarray, folds: int, seed: int, groups: np.ndarray | None = None,
               jobs: int = 1) -> dict[str, float]:
    """Out-of-fold balanced accuracy of each family telling rows of a (n, d) from rows of b (m, d), by
    stratified k-fold; every fold of every family on `jobs` processes (the same result for any number).

    groups (n + m,) int, the rows of a then b: rows of one group (a drive) stay in one fold, so that the
    classifier cannot recognise a drive it trained on (None: each row its own group)."""
    from joblib import Parallel, delayed
    from sklearn.metrics import balanced_accuracy_score
    from sklearn.model_selection import StratifiedGroupKFold

    x = np.concatenate([a, b]).astype(np.float64)
    y = np.concatenate([np.zeros(len(a), np.int64), np.ones(len(b), np.int64)])
    groups = np.arange(len(y)) if groups is None else groups
    splits = list(StratifiedGroupKFold(folds, shuffle=True, random_state=seed).split(x, y, groups))
    tasks = [(f, seed, x, y, train, test) for f in FAMILIES for train, test in splits]
    preds = Parallel(n_jobs=min(jobs, len(tasks)))(delayed(_fold)(*t) for t in tasks)
    out = {}
    for k, family in enumerate(FAMILIES):
        pred = np.empty_like(y)
        for (_, test), p in zip(splits, preds[k * folds : (k + 1) * folds]):
            pred[test] = p
        out[family] = float(balanced_accuracy_score(y, pred))
    return out


def two_sample(a: np.ndarray, b: np.ndarray, cap: int, folds: int, seed: int, least: int,
               groups_a: np.ndarray | None = None, groups_b: np.ndarray | None = None, jobs: int = 1) -> dict:
    """One C2ST of feature sets a (n, d) and b (m, d), rows grouped by groups_a (n,) and groups_b (m,) int
    (None: a group per row; a's and b's groups are told apart), on `jobs` processes: {"n": rows per side, one
    accuracy per family, "accuracy": the highest}; accuracies None when a side has fewer than `least` (and
    2 * folds) rows or there are fewer groups than folds."""
    ia, ib = draw(len(a), len(b), cap, seed)
    ga = np.arange(len(a)) if groups_a is None else np.asarray(groups_a)
    gb = np.arange(len(b)) if groups_b is None else np.asarray(groups_b)
    groups = np.concatenate([ga[ia] * 2, gb[ib] * 2 + 1])  # even: a's groups, odd: b's
    out: dict = {"n": len(ia)}
    if len(ia) < max(least, 2 * folds) or len(np.unique(groups)) < folds:
        return out | dict.fromkeys(FAMILIES) | {"accuracy": None}
    out |= accuracies(a[ia], b[ib], folds, seed, groups, jobs)
    return out | {"accuracy": max(out[f] for f in FAMILIES)}


def breakdown(a: np.ndarray, b: np.ndarray, halves: tuple[np.ndarray, np.ndarray], a_bin: np.ndarray,
              b_bin: np.ndarray, bins: list[str], groups: dict[str, np.ndarray], cap: int, folds: int,
              seed: int, least: int, drives: np.ndarray | None = None, jobs: int = 1) -> dict:
    """The C2ST of a (real) against b (synthetic) with its reference and breakdowns.

    halves: the two real halves as row masks of a (n,) bool, the reference test; a_bin (n,) and b_bin (m,):
    each row's bin index into `bins` (-1: none); groups: feature group name -> its columns; drives (n,) int:
    the drive of each row of a (rows of a drive stay in one fold; None: none); cap, folds, seed, least, jobs
    as in `two_sample`. Returns {"test", "reference", "bins": [{"bin", "test", "reference"}], "groups":
    [{"group", "test"}]}, every test and reference from `two_sample`."""
    h1, h2 = halves
    drives = np.arange(len(a)) if drives is None else drives

    def test(rows_a: np.ndarray, rows_b: np.ndarray, cols: np.ndarray | slice = slice(None)) -> dict:
        return two_sample(a[rows_a][:, cols], b[rows_b][:, cols], cap, folds, seed, least, drives[rows_a],
                          jobs=jobs)

    def reference(rows: np.ndarray) -> dict:
        return two_sample(a[rows & h1], a[rows & h2], cap, folds, seed, least, drives[rows & h1],
                          drives[rows & h2], jobs)

    every_a, every_b = np.ones(len(a), bool), np.ones(len(b), bool)
    out = {"test": test(every_a, every_b), "reference": reference(every_a)}
    out["bins"] = [{"bin": name, "test": test(a_bin == k, b_bin == k), "reference": reference(a_bin == k)}
                   for k, name in enumerate(bins)]
    out["groups"] = [{"group": name, "test": test(every_a, every_b, cols)} for name, cols in groups.items()]
    return out
