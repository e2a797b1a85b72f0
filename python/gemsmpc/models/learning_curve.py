"""The learning curve: what more logging time buys the learned models.

A point (n, seed) trains the model set of `gemsmpc train` (:func:`gemsmpc.models.training.
train_models`: normalisation, f̂, the uncertainty model, the Gaussian model) on the first n
records of a data set's training split — nested prefixes of one time-ordered campaign, so a
larger n is the same campaign logged longer — and scores it on the data set's whole test
split, the same records for every n (:mod:`gemsmpc.models.scores`: f̂ MSE, energy score and
CRPS of the residual law; no true law needed). n counts records, usable or not (a failed
cycle costs logging time too); ``n_train_used`` is how many of them were fitted on.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from gemsmpc.models.scores import TestRecords, fhat_mse, residual_scores, test_records
from gemsmpc.models.training import MIN_TRAIN_RECORDS, TrainConfig, train_models, usable_mask

#: Keys of a point's scores (besides size, seed and bookkeeping), for readers of the file.
SCORE_KEYS = ("fhat_mse", "uncertainty", "gaussian")


def n_train_records(ds: Any) -> int:
    """Records of the training split (usable or not)."""
    return int(np.count_nonzero(np.asarray(ds.is_train, dtype=bool)))


def prefix_mask(ds: Any, size: int) -> np.ndarray:
    """(n,) bool: the first ``size`` training records (in time order) and every test record;
    ValueError (one line) if the training split has fewer than ``size`` records."""
    is_train = np.asarray(ds.is_train, dtype=bool)
    idx = np.flatnonzero(is_train)
    if not 1 <= size <= len(idx):
        raise ValueError(f"size {size}: the training split has {len(idx)} records "
                         f"(sizes must be 1 ... {len(idx)})")
    mask = ~is_train
    mask[idx[:size]] = True
    return mask


def check_sizes(ds: Any, sizes: tuple[int, ...], system: Any) -> None:
    """ValueError (one line) for a size beyond the training split or whose prefix has fewer
    than ``MIN_TRAIN_RECORDS`` usable records — before any training."""
    n = n_train_records(ds)
    big = [s for s in sizes if s > n]
    if big:
        raise ValueError(f"--sizes {','.join(map(str, big))}: the training split has only {n} "
                         f"records")
    usable = usable_mask(ds, system) & np.asarray(ds.is_train, dtype=bool)
    cum = np.cumsum(usable[np.asarray(ds.is_train, dtype=bool)])
    for s in sizes:
        if cum[s - 1] < MIN_TRAIN_RECORDS:
            raise ValueError(f"--sizes {s}: the first {s} training records hold "
                             f"{int(cum[s - 1])} usable ones (at least {MIN_TRAIN_RECORDS} "
                             f"needed)")


def curve_point(ds: Any, size: int, config: TrainConfig, system: Any, score_samples: int,
                progress: bool = False) -> tuple[Any, dict[str, Any]]:
    """Train on the first ``size`` training records of the Dataset ``ds`` with ``config``
    (its seed is the point's seed) and score on the test split. Returns (Models, the point:
    a JSON-ready dict with size, seed, n_train_used, test_digest, the scores of
    :data:`SCORE_KEYS` and timings [s])."""
    sub = ds.subset(prefix_mask(ds, size))
    t0 = time.perf_counter()
    models = train_models(sub, config, progress=progress, system=system)
    t_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    point = {"size": int(size), "seed": int(config.seed),
             "n_train_used": int(models.info["data"]["n_train_used"]),
             **score_models(models, test_records(sub, system), score_samples, config.seed)}
    point["timings"] = {"training_s": t_train, "scoring_s": time.perf_counter() - t0}
    return models, point


def score_models(models: Any, t: TestRecords, score_samples: int, seed: int) -> dict[str, Any]:
    """The held-out scores of a model set on the test records ``t``: test_digest,
    n_test_used, fhat_mse (per state), and per residual model (``uncertainty``,
    ``gaussian``) the energy score and CRPS of :func:`gemsmpc.models.scores.residual_scores`."""
    s = models.system
    res = s.dims.residual
    res_labels = [s.state_labels[i] for i in res]
    return {
        "test_digest": t.digest,
        "n_test_used": t.n,
        "fhat_mse": fhat_mse(models.prediction, t, list(s.state_labels)),
        "uncertainty": residual_scores(models.uncertainty, models.prediction, t, res,
                                       res_labels, score_samples, seed),
        "gaussian": residual_scores(models.gaussian, models.prediction, t, res, res_labels,
                                    score_samples, seed),
    }
