"""Held-out scores of a trained model set that need no true residual law: f̂'s mean square
error and proper scores of the one-step residual law, on the usable records of a data set's
test split (:func:`gemsmpc.models.training.usable_mask`), for any System.

- Fixed units. "Normalised" values divide each state by ``scale``, the population std of
  x_k over the usable test records (:func:`test_records`): it depends on the test split
  only, so scores of models trained on different training sets share one unit.
- f̂: MSE of x_{k+1} − f̂(x_k, u_k) per state, physical (the state's unit²) and normalised.
- Residual law: at each test record i, m draws g_ij of the uncertainty model at the record's
  conditioning state x_i are compared with the observed residual y_i = x_{i,k+1} − f̂(x_i,
  u_i) on the residual states. ``energy_score``: the mean over records of
  (1/m) Σ_j ‖g_ij − y_i‖ − Σ_{j≠l} ‖g_ij − g_il‖ / (2 m (m − 1)) in normalised units
  (the unbiased estimate of :func:`gemsmpc.models.energy.energy_score`, β = 1);
  ``crps``: the same per residual state (the energy score of one dimension is the CRPS),
  physical (the state's unit) and normalised. Lower is better; both are strictly proper, so
  they rank the law f̂ + g of x_{k+1} itself (the score of g at y equals the score of
  f̂ + g at x_{k+1}).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from gemsmpc.models.energy import energy_score
from gemsmpc.models.networks import F64
from gemsmpc.models.normalisation import resolve_system, take_residual
from gemsmpc.models.training import MIN_TEST_RECORDS, data_arrays, usable_mask

#: Test records scored at a time (m draws each: memory ∝ chunk · m²).
CHUNK = 1024


@dataclass(frozen=True)
class TestRecords:
    """The usable test records of a data set: x (n, n_x), u (n, n_u), x_next (n, n_x)
    physical, ``scale`` (n_x,) the std of x over them (zero spreads: 1), ``digest`` the
    SHA-256 of their cycle indices and values (identical test data ⇔ identical digest)."""

    x: F64
    u: F64
    x_next: F64
    scale: F64
    digest: str
    n_records: int

    @property
    def n(self) -> int:
        return int(self.x.shape[0])


def test_records(ds: Any, system: Any = None) -> TestRecords:
    """The usable records of ``ds``'s test split (``is_train`` false) and their scale;
    ValueError if fewer than ``MIN_TEST_RECORDS``."""
    s = resolve_system(system)
    x, u, xn = data_arrays(ds, s)
    is_test = ~np.asarray(ds.is_train, dtype=bool)
    te = usable_mask(ds, s) & is_test
    if te.sum() < MIN_TEST_RECORDS:
        raise ValueError(f"the test split has {int(te.sum())} usable records (at least "
                         f"{MIN_TEST_RECORDS} needed)")
    h = hashlib.sha256()
    cycle = np.asarray(getattr(ds, "cycle", np.flatnonzero(is_test)))
    h.update(np.ascontiguousarray(cycle[te], dtype="<i8").tobytes())
    for a in (x[te], u[te], xn[te]):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    sd = x[te].std(0)
    return TestRecords(x[te], u[te], xn[te], np.where(sd > 0, sd, 1.0), h.hexdigest(),
                       int(is_test.sum()))


def fhat_mse(prediction: Any, t: TestRecords, labels: list[str]) -> dict[str, dict[str, float]]:
    """MSE of f̂ on the test records per state (keyed by ``labels``, the state labels):
    ``physical`` (unit²) and ``normalised`` (divided by ``t.scale``²)."""
    err = t.x_next - prediction.predict(t.x, t.u)
    mse = np.mean(err**2, axis=0)
    return {"physical": dict(zip(labels, mse.tolist(), strict=True)),
            "normalised": dict(zip(labels, (mse / t.scale**2).tolist(), strict=True))}


def residual_scores(model: Any, prediction: Any, t: TestRecords, residual: tuple[int, ...],
                    labels: list[str], n_samples: int, seed: int) -> dict[str, Any]:
    """Energy score (normalised) and CRPS per residual state (physical, normalised; keyed by
    ``labels``, the residual states' labels) of ``model`` (``generate(x (k, n_x), rng) ->
    (k, n_r)``) with ``n_samples`` >= 2 draws per test record (module docstring)."""
    if n_samples < 2:
        raise ValueError(f"residual_scores: n_samples must be >= 2, got {n_samples}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5C07E]))
    sr = take_residual(t.scale, residual)
    y = take_residual(t.x_next, residual) - take_residual(prediction.predict(t.x, t.u),
                                                          residual)
    n_r = y.shape[1]
    es, crps = 0.0, np.zeros(n_r)
    for i in range(0, t.n, CHUNK):
        xs, yc = t.x[i:i + CHUNK], y[i:i + CHUNK]
        k = xs.shape[0]
        g = np.asarray(model.generate(np.tile(xs, (n_samples, 1)), rng)).reshape(
            n_samples, k, n_r)
        gt, yt = torch.from_numpy(g / sr), torch.from_numpy(yc / sr)
        es += k * float(energy_score(yt, gt))
        for j in range(n_r):
            crps[j] += k * float(energy_score(yt[:, j:j + 1], gt[:, :, j:j + 1]))
    es, crps = es / t.n, crps / t.n
    return {"energy_score": es,
            "crps": dict(zip(labels, (crps * sr).tolist(), strict=True)),
            "crps_normalised": dict(zip(labels, crps.tolist(), strict=True))}
