"""`gemsmpc learning-curve`: held-out scores of the models of `gemsmpc train` against the
number of training records (nested prefixes of the campaign's training split, one fixed test
split), per size and seed, in OUT/learning_curve.json and OUT/learning_curve.png; resumable."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from gemsmpc.commands import distinct_ints, int_at_least
from gemsmpc.commands.train import add_training_options

JSON_NAME = "learning_curve.json"
FORMAT_NAME = "gemsmpc.learning_curve"
FORMAT_VERSION = 1
DEFAULT_SCORE_SAMPLES = 32


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "learning-curve",
        help="held-out model scores against the number of training records",
        description=(
            "For each size n (--sizes) and seed (--seeds), train the models of `gemsmpc train` "
            "(f̂, the uncertainty model, the Gaussian model) on the first n records of the "
            "training split of DIR (written by `gemsmpc data` or `gemsmpc import`) and score "
            "them on the data set's whole test split, the same for every n: f̂'s MSE per "
            "state, the energy score and the CRPS per residual state of the residual law "
            "(no true law needed). Writes OUT/learning_curve.json after each point (a point "
            "already there with the same settings is skipped) and OUT/learning_curve.png."
        ),
    )
    p.add_argument("--data", type=Path, required=True, metavar="DIR", help="dataset directory")
    p.add_argument("--sizes", type=distinct_ints(1), required=True, metavar="N,N,...",
                   help="training records per point, distinct (e.g. 5000,15000,50000)")
    p.add_argument("--seeds", type=distinct_ints(0), default=(0,), metavar="S,S,...",
                   help="training seeds, distinct, >= 0 (default 0)")
    p.add_argument("--out", type=Path, default=Path("results/learning_curve"), metavar="DIR",
                   help="output directory (default results/learning_curve)")
    add_training_options(p)
    p.add_argument("--score-samples", type=int_at_least(2), default=DEFAULT_SCORE_SAMPLES,
                   metavar="M", help="model draws per test record in the energy score and "
                                     f"CRPS (default {DEFAULT_SCORE_SAMPLES})")
    p.add_argument("--save-models", action="store_true",
                   help="also write each point's models to OUT/models/n<N>-seed<S>")
    p.add_argument("--closed-loop-runs", type=int_at_least(2), default=None, metavar="R",
                   help="plant with a true residual law only (the virtual engine): each point "
                        "also gets the truth ceiling on its f̂, the fidelity against the true "
                        "law and a paired study of NMPC, PC-/GEM-SMPC and their ceilings with "
                        "R runs (the system's protocol): the share of the room each realises "
                        "(OUT/points/n<N>-seed<S>)")
    p.add_argument("--closed-loop-cycles", type=int_at_least(2), default=None, metavar="C",
                   help="cycles per run of those studies (default: the system's protocol; "
                        "fewer: its schedule's rows evenly spaced)")
    p.add_argument("--eval-samples", type=int_at_least(100), default=None, metavar="N",
                   help="samples per conditional state of the fidelity evaluation (default "
                        "that of gemsmpc train)")
    p.add_argument("--workers", type=int_at_least(1), default=None, metavar="N",
                   help="worker processes of those studies (default: one per core)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def settings_of(args: argparse.Namespace, cfg: Any, ds: Any) -> dict[str, Any]:
    """What a point's numbers depend on besides its size and seed (a resumed run must match):
    the models' configurations, the scoring draws, the system and the data set's hashes."""
    system = args.system
    meta = ds.metadata
    return {
        "uncertainty": cfg.uncertainty,
        "uncertainty_config": cfg.resolved_uncertainty_config(system).to_dict(),
        "prediction": cfg.prediction.to_dict(),
        "score_samples": int(args.score_samples),
        "training_records": "the first n records of the training split",
        "test_records": "the usable records of the data set's test split (all n)",
        "system": {"name": system.name, "digest": system.digest()},
        "dataset": {"file_sha256": meta.get("file_sha256"),
                    "data_sha256": meta.get("data_sha256")},
        # absent without the option (files from before it stay valid)
        **({"closed_loop": {"runs": int(args.closed_loop_runs),
                            "cycles": args.closed_loop_cycles,
                            "eval_samples": args.eval_samples}}
           if getattr(args, "closed_loop_runs", None) else {}),
    }


def _load(path: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """The existing document at ``path`` (None: none), refused (ValueError) if its settings
    are not ``settings``."""
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); remove it or use another "
                         "--out") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a {FORMAT_NAME} file; use another --out")
    old = json.loads(json.dumps(doc.get("settings")))
    new = json.loads(json.dumps(settings))
    if old != new:
        keys = sorted(k for k in set(old or {}) | set(new)
                      if (old or {}).get(k) != new.get(k))
        raise ValueError(f"{path} was made with other settings (differing: "
                         f"{', '.join(keys)}); use another --out or remove the file")
    return doc


def _new_doc(settings: dict[str, Any], args: argparse.Namespace, ds: Any, t: Any
             ) -> dict[str, Any]:
    from gemsmpc.models.learning_curve import n_train_records

    s = args.system
    res = s.dims.residual
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "settings": settings,
        "dataset": {"path": str(args.data), "n_records": int(len(ds.is_train)),
                    "n_train_records": n_train_records(ds),
                    "n_test_records": t.n_records},
        "test": {"n_records": t.n_records, "n_used": t.n, "digest": t.digest,
                 "scale": dict(zip(s.state_labels, t.scale.tolist(), strict=True)),
                 "residual_labels": [s.state_labels[i] for i in res]},
        "units": {
            "state_units": dict(zip(s.state_labels, s.state_units, strict=True)),
            "normalised": "each state divided by test.scale (its std over the usable test "
                          "records; the same for every size)",
            "fhat_mse": "physical: unit^2; normalised: (unit / scale)^2",
            "energy_score": "normalised residual-state units",
            "crps": "physical: the residual state's unit; crps_normalised: divided by scale",
        },
        "points": [],
    }


def run(args: argparse.Namespace) -> int:
    from gemsmpc.commands.train import train_config, uncertainty_config
    from gemsmpc.fileio import atomic_write_json, jsonable
    from gemsmpc.models.learning_curve import check_sizes, curve_point
    from gemsmpc.models.scores import test_records
    from gemsmpc.plant.dataset import load_dataset
    from gemsmpc.progress import progress_bar
    from gemsmpc.report.learning_curve_figure import NAME, plot_learning_curve

    kind, ucfg = uncertainty_config(args)  # bad flags fail before the data is read
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    runs = getattr(args, "closed_loop_runs", None)
    if runs:
        from gemsmpc.commands.train import variant_configs
        from gemsmpc.experiments.data_value import check_true_law, closed_loop_point
        from gemsmpc.models.learning_curve import prefix_mask
        from gemsmpc.models.parallel import default_workers

        check_true_law(args.system)  # before any training
        truth_config = variant_configs(args, ["truth"], args.system)["truth"]
        workers = args.workers or default_workers()
    ds = load_dataset(args.data, args.system)
    check_sizes(ds, args.sizes, args.system)
    t = test_records(ds, args.system)
    settings = settings_of(args, train_config(args, 0, kind, ucfg), ds)
    path = out / JSON_NAME
    doc = _load(path, settings) or _new_doc(settings, args, ds, t)
    if doc["test"]["digest"] != t.digest:
        raise ValueError(f"{path}: its test split (digest {doc['test']['digest'][:12]}) is not "
                         f"this data set's ({t.digest[:12]})")
    done = {(p["size"], p["seed"]) for p in doc["points"]}
    todo = [(n, s) for n in sorted(args.sizes) for s in args.seeds if (n, s) not in done]
    skipped = len(args.sizes) * len(args.seeds) - len(todo)
    if skipped:
        print(f"resuming: {skipped} point(s) already in {path}")
    out.mkdir(parents=True, exist_ok=True)
    bar = progress_bar(todo, enabled=not args.no_progress, desc="learning curve",
                       unit="pt")
    for n, seed in bar:
        bar.set_postfix(n=n, seed=seed)
        models, point = curve_point(ds, n, train_config(args, seed, kind, ucfg), args.system,
                                    args.score_samples, progress=not args.no_progress)
        if point["test_digest"] != t.digest:  # the prefix must keep the whole test split
            raise RuntimeError(f"size {n}: the scored test records differ from the data set's")
        if args.save_models:
            from gemsmpc.models.io import save_models

            point["models_dir"] = str(save_models(models, out / "models" /
                                                  f"n{n}-seed{seed}").parent)
        if runs:
            point.update(closed_loop_point(
                models, ds.subset(prefix_mask(ds, n)), seed, runs,
                out / "points" / f"n{n}-seed{seed}", workers, progress=not args.no_progress,
                truth_config=truth_config, cycles=args.closed_loop_cycles,
                eval_samples=args.eval_samples))
        doc["points"] = sorted([*doc["points"], jsonable(point)],
                               key=lambda p: (p["size"], p["seed"]))
        atomic_write_json(path, doc, sort_keys=False)
        print(format_point(point, kind), flush=True)
    bar.close()
    fig = plot_learning_curve(doc, out / NAME)
    print(format_table(doc))
    print(f"wrote    {path}, {fig}")
    return 0


def format_point(p: dict[str, Any], kind: str) -> str:
    """One line of a point: f̂ MSE (normalised, mean over states), energy scores (and the
    closed loop's shares of the room)."""
    mse = p["fhat_mse"]["normalised"]
    line = (f"n {p['size']} seed {p['seed']}: f̂ MSE {sum(mse.values()) / len(mse):.4g} "
            f"(normalised, mean over states), energy score {kind} "
            f"{p['uncertainty']['energy_score']:.4f}, Gaussian "
            f"{p['gaussian']['energy_score']:.4f}")
    cl = p.get("closed_loop")
    if cl:
        metric = next(iter(cl["room"]))
        shares = ", ".join(f"{row} {v[metric]['value']:+.2f} [{v[metric]['ci95'][0]:+.2f}, "
                           f"{v[metric]['ci95'][1]:+.2f}]" for row, v in cl["share"].items())
        line += f"; share of the {metric} room: {shares}"
    return line


def format_table(doc: dict[str, Any]) -> str:
    """Per size: the seeds, f̂ MSE (normalised, mean over states), energy score of the
    uncertainty model and of the Gaussian model, each the mean over the seeds."""
    kind = doc["settings"]["uncertainty"]
    lines = [f"{'n':>8s} {'seeds':>5s} {'f̂ MSE (norm.)':>14s} {'ES ' + kind:>12s} "
             f"{'ES Gaussian':>12s}"]
    sizes = sorted({p["size"] for p in doc["points"]})
    for n in sizes:
        pts = [p for p in doc["points"] if p["size"] == n]
        mse = [sum(p["fhat_mse"]["normalised"].values()) / len(p["fhat_mse"]["normalised"])
               for p in pts]
        es = [p["uncertainty"]["energy_score"] for p in pts]
        eg = [p["gaussian"]["energy_score"] for p in pts]
        lines.append(f"{n:8d} {len(pts):5d} {sum(mse) / len(mse):14.4g} "
                     f"{sum(es) / len(es):12.4f} {sum(eg) / len(eg):12.4f}")
    return "\n".join(lines)
