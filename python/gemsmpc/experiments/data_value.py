"""What a model set buys in the closed loop: the learning curve's `--closed-loop-runs`
(docs/models.md, "How much data").

On a plant with a true residual law (a simulated plant), a point of the learning curve (its
models, trained on the first n records) also gets

- the truth-ceiling variant on its f̂ (`variants.train_variants`, trained on the point's own
  training records, so the ceiling differs from the learned law in that one ingredient);
- the fidelity of its uncertainty model against the true law
  (`evaluation.evaluate_models`: the visit-weighted energy distance and the pass/fail of the
  fidelity targets, where the system has them);
- a paired closed-loop study of `CONTROLLERS` (NMPC, PC- and GEM-SMPC on the learned model
  and on the ceiling; the system's protocol, `runs` runs, no plan check), whose summary gives
  the room (NMPC minus the best ceiling row) and each row's share of it with its 95 % CI
  (`ablation.room_and_gain`).

Every part is written under the point's folder and reused when complete, so an interrupted
curve resumes.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

__all__ = ["CONTROLLERS", "check_true_law", "closed_loop_point"]

#: The rows of a point's study: NMPC (the room's nominal), the sample controllers on the
#: learned model and on the truth ceiling (the room's ceiling rows).
CONTROLLERS = ("nmpc", "pc", "gem", "pc-truth", "gem-truth")


def check_true_law(system: Any) -> None:
    """ValueError (one line) unless the system's plant has a true residual law."""
    from gemsmpc.models.truth import system_has_truth_law

    if not system_has_truth_law(system):
        raise ValueError(f"--closed-loop-runs: system {system.name!r} has no true residual "
                         "law (the truth ceiling, and so the room, needs one: a simulated "
                         "plant whose class provides residual_law())")


def _fidelity(summary: dict[str, Any], kind: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    vwe = summary.get("visit_weighted_energy")
    if vwe:
        out["visit_weighted_energy"] = vwe["models"]
    fid = summary.get("fidelity")
    if fid:
        out["targets_passed"] = {k: bool(v.get("passed")) for k, v in fid.items()}
        if kind in fid:
            out["targets"] = {k: v for k, v in fid[kind].items()
                              if isinstance(v, dict) and "worst" in v}
    if summary.get("grid_fidelity"):
        out["grid_fidelity"] = summary["grid_fidelity"]
    return out


def closed_loop_point(models: Any, train: Any, seed: int, runs: int, folder: Path,
                      workers: int = 1, progress: bool = False, truth_config: Any = None,
                      cycles: int | None = None, eval_samples: int | None = None
                      ) -> dict[str, Any]:
    """The closed-loop part of one point (module doc): `models` its Models (trained on the
    Dataset `train`, the point's records), `seed` its seed, `truth_config` the ceiling's
    configuration (None: the default). The study runs the system's protocol, or with
    `cycles` that many cycles with its schedule's rows evenly spaced (as the main job's
    `--quick`). Writes `folder/models` (with the truth variant), `folder/fidelity.json` and
    the study `folder/study`; returns the point's `fidelity` and `closed_loop` entries."""
    from gemsmpc.experiments.protocol import StudySettings
    from gemsmpc.experiments.runner import run_study
    from gemsmpc.experiments.summary import summarize
    from gemsmpc.fileio import atomic_write_json, jsonable
    from gemsmpc.models.evaluation import EvaluationConfig, evaluate_models, row_name
    from gemsmpc.models.io import load_models, save_models
    from gemsmpc.models.variants import train_variants

    system = models.system
    mdir = folder / "models"
    if not (mdir / "models.json").is_file():
        variants = train_variants(train, models, {"truth": truth_config}, seed,
                                  progress=progress)
        save_models(replace(models, variants=variants), mdir)
    fpath = folder / "fidelity.json"
    if not fpath.is_file():
        m = load_models(mdir, system=system)
        ecfg = EvaluationConfig(seed=seed, **({} if eval_samples is None else
                                               {"n_samples": eval_samples}))
        ev = evaluate_models(m, train, None, ecfg, progress=False,
                             others={row_name(k): v.uncertainty for k, v in m.variants.items()})
        atomic_write_json(fpath, jsonable(_fidelity(ev.summary, row_name(m.uncertainty.kind))))
    fidelity = json.loads(fpath.read_text())
    rows = len(system.reference.schedule)
    settings = StudySettings(controllers=CONTROLLERS, runs=runs, system=system,
                             plan_check_draws=0,
                             **({} if cycles is None else
                                {"cycles": cycles, "segment": max(1, cycles // rows)}))
    sdir = folder / "study"
    run_study(settings, sdir, models_dir=mdir, workers=workers, progress=progress)
    s = summarize(sdir)
    if "room" not in s:  # e.g. every run of a row failed
        raise RuntimeError(f"{sdir}: the study has no room (NMPC and a ceiling row need 2 or "
                           "more complete runs in common); see its summary.json")
    return {
        "fidelity": fidelity,
        "closed_loop": {
            "runs": runs,
            "study": str(sdir),
            "room": {k: v for k, v in s["room"].items() if isinstance(v, dict)},
            "share": {row: s["gain_realised"][row] for row in ("pc", "gem")
                      if row in s["gain_realised"]},
            "variance": {c: {k: e[k] for k in e if k.endswith("_variance")}
                         for c, e in s["controllers"].items()},
        },
    }
