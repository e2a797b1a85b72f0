"""`gemsmpc train`: fit f̂, the uncertainty model (``--uncertainty energy|wae|wae-paper|truth``)
and the Gaussian residual model of the system (``--system``, default the virtual engine),
evaluate, write files."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least
from gemsmpc.fileio import atomic_write_text, jsonable
from gemsmpc.models.networks import ACTIVATIONS
from gemsmpc.models.uncertainty import DEFAULT_KIND, REGISTRY
from gemsmpc.models.wae import LATENT_MMD, WaeConfig

EVALUATION_NAME = "evaluation.json"
#: Peak memory per `--eval-samples` sample [bytes]: the evaluation keeps 4 sample sets
#: (n, 2) for each of its 8 states and decodes n latent draws at a time, with margin.
BYTES_PER_EVAL_SAMPLE = 2048


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train",
        help="train the prediction and uncertainty models on a dataset",
        description=(
            "Fit the normalisation, the prediction model f̂, the uncertainty model (--uncertainty) "
            "and the Gaussian residual model of the system (--system) on the training split of "
            "DIR (written by `gemsmpc data`), evaluate them against the test data and, for a "
            "plant with a true residual law (the virtual engine), against that law, and write "
            "models.json, weights.npz, evaluation.json and figures to --out."
        ),
    )
    p.add_argument("--data", type=Path, required=True, metavar="DIR", help="dataset directory")
    p.add_argument("--out", type=Path, default=Path("results/models"), metavar="DIR",
                   help="output directory (default results/models)")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="S",
                   help="seed of training and evaluation (default 0)")
    add_training_options(p)
    p.add_argument("--variants", default=None, metavar="TYPE,TYPE",
                   help="also train these uncertainty types (default configurations) on the "
                        "same f̂ into OUT/variants/TYPE, for paired ablations (e.g. "
                        "truth,wae-paper; the study's *-truth / *-paper controllers use them)")
    p.add_argument("--eval-samples", type=int_at_least(100), default=100_000, metavar="N",
                   help="samples per conditional state in the evaluation (default 100000)")
    p.add_argument("--workers", type=int_at_least(1), default=None, metavar="N",
                   help="processes that train the uncertainty model and the variants side by "
                        "side (each on one thread; the same models as one after the other), "
                        "and the evaluation's threads (the same numbers; default: one per "
                        "core)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def add_training_options(p: argparse.ArgumentParser) -> None:
    """The options of f̂ and the uncertainty model (``--epochs-fhat``, ``--uncertainty`` and
    its configuration), shared by the commands that train (`gemsmpc train`, `gemsmpc
    learning-curve`); :func:`train_config` reads them."""
    p.add_argument("--epochs-fhat", type=int_at_least(1), default=None, metavar="N",
                   help="f̂ training epochs (default 120)")
    p.add_argument("--uncertainty", choices=tuple(REGISTRY), default=None,
                   help=f"uncertainty model (default {DEFAULT_KIND}): energy = energy-score "
                        "generator; wae = WAE with the latent independent of the state (joint "
                        "latent MMD, encoder Q(W|Y,X)); wae-paper = the literal paper WAE "
                        "(marginal latent MMD, Q(W|Y)); truth = truth ceiling (virtual engine "
                        "only), distilled from the engine's true r(x, w). Without it, "
                        "--latent-mmd / --encoder-input select a WAE (joint or no --latent-mmd: "
                        "wae; marginal: wae-paper)")
    p.add_argument("--epochs-uncertainty", "--epochs-wae", dest="epochs_uncertainty",
                   type=int_at_least(1), default=None, metavar="N",
                   help="uncertainty-model training epochs, of the variants too (default: "
                        "the type's: energy 400, wae / wae-paper 15 (the paper's), truth 600); "
                        "--epochs-wae is the older name")
    p.add_argument("--truth-states", type=int_at_least(2), default=None, metavar="N",
                   help="truth ceiling (the type or a variant): N states per epoch and in its "
                        "residual-scaling draw (default 40000 and 100000; a short job on a "
                        "plant whose true law is costly per state trains on fewer)")
    p.add_argument("--decoder-activation", choices=[a for a in ACTIVATIONS if a != "identity"],
                   default=None,
                   help=f"decoder hidden activation (default {WaeConfig.decoder_activation})")
    p.add_argument("--decoder-hidden", type=_widths, default=None, metavar="W,W,...",
                   help="decoder hidden widths (default 30,30,30: the paper's 3 x 30)")
    p.add_argument("--encoder-input", choices=("y", "yx"), default=None,
                   help="WAE only: encoder Q(W|Y) (y; wae-paper default) or Q(W|Y,X) (yx; wae "
                        "default)")
    p.add_argument("--latent-mmd", choices=LATENT_MMD, default=None,
                   help="WAE only: latent MMD on w alone (marginal = wae-paper) or on the pairs "
                        "(w, x) (joint = wae)")


def _widths(text: str) -> tuple[int, ...]:
    try:
        w = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers, got {text!r}") from None
    if not w or min(w) < 1:
        raise argparse.ArgumentTypeError(f"widths must be >= 1, got {text!r}")
    return w


def _system(args: argparse.Namespace) -> Any:
    from gemsmpc.system import load_system

    return load_system(getattr(args, "system", None))


def _truth_states(cfg: Any, args: argparse.Namespace) -> Any:
    """``cfg`` with ``--truth-states`` applied if it is a truth-ceiling configuration."""
    from dataclasses import replace

    from gemsmpc.models.truth import TruthConfig

    n = getattr(args, "truth_states", None)
    if n is None or not isinstance(cfg, TruthConfig):
        return cfg
    return replace(cfg, states_per_epoch=n, scale_states=n)


def uncertainty_config(args: argparse.Namespace) -> tuple[str, Any]:
    """(type, configuration) of the uncertainty model from the flags, with the latent
    dimension of the system (``args.system``; none: the virtual engine); ValueError naming
    the conflict for flags that do not belong to the type, and (one line) for the truth
    ceiling of a system whose plant has no true residual law."""
    from dataclasses import replace

    from gemsmpc.models.uncertainty import get_type

    wae_flags = [f for f, v in (("--latent-mmd", args.latent_mmd),
                                ("--encoder-input", args.encoder_input)) if v is not None]
    kind = args.uncertainty
    if kind is None:
        kind = (("wae-paper" if args.latent_mmd == "marginal" else "wae") if wae_flags
                else DEFAULT_KIND)
    utype = get_type(kind)
    system = _system(args)
    if kind == "truth":
        from gemsmpc.models.truth import truth_law

        truth_law(system)  # refused (one line) for a plant without a true residual law
    cfg = replace(utype.default_config(), latent_dim=system.dims.n_w)
    if utype.config_type is WaeConfig:
        if args.latent_mmd is not None and args.latent_mmd != cfg.latent_mmd:
            other = "wae" if args.latent_mmd == "joint" else "wae-paper"
            raise ValueError(f"--uncertainty {kind} has --latent-mmd {cfg.latent_mmd}; "
                             f"--latent-mmd {args.latent_mmd} is --uncertainty {other}")
        if args.encoder_input is not None:
            cfg = replace(cfg, encoder_conditioning=args.encoder_input == "yx")
    elif wae_flags:
        raise ValueError(f"{' and '.join(wae_flags)} only apply to --uncertainty wae|wae-paper, "
                         f"not {kind}")
    if args.epochs_uncertainty is not None:
        cfg = replace(cfg, epochs=args.epochs_uncertainty)
    cfg = _truth_states(cfg, args)
    if args.decoder_activation is not None:
        cfg = replace(cfg, decoder_activation=args.decoder_activation)
    if args.decoder_hidden is not None:
        cfg = replace(cfg, decoder_hidden=args.decoder_hidden)
    utype.check_config(cfg)
    return kind, cfg


def run(args: argparse.Namespace) -> int:
    from gemsmpc.plant.dataset import load_dataset

    t_start = time.perf_counter()
    check_args(args)
    ds = load_dataset(args.data)
    warn_thin_coverage(ds)
    return train_dataset(ds, args, t_start)


def warn_thin_coverage(ds: Any) -> None:
    """Print the coverage report's warnings (`gemsmpc.plant.coverage`: a reference point of
    the protocol where the data is thin) on stderr, as `gemsmpc data` / `import` do."""
    import sys

    from gemsmpc.plant.coverage import coverage_report

    for w in coverage_report(ds)["warnings"]:
        print(f"gemsmpc train: warning: {w}", file=sys.stderr)


def check_args(args: argparse.Namespace) -> tuple[str, Any, tuple[str, ...]]:
    """Everything about the flags that can fail before the data is read: (type,
    configuration, variant types)."""
    from gemsmpc.limits import check_memory
    from gemsmpc.models.variants import parse_variants

    kind, ucfg = uncertainty_config(args)
    variant_kinds = parse_variants(args.variants, kind) if args.variants is not None else ()
    if "truth" in variant_kinds:
        from gemsmpc.models.truth import truth_law

        truth_law(_system(args))  # one line for a plant without a true residual law
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    check_memory(
        float(args.eval_samples) * BYTES_PER_EVAL_SAMPLE,
        f"an evaluation with {args.eval_samples} samples per state (--eval-samples)",
        "choose fewer samples",
    )
    return kind, ucfg, variant_kinds


def train_config(args: argparse.Namespace, seed: int, kind: str | None = None,
                 ucfg: Any = None) -> Any:
    """The :class:`gemsmpc.models.training.TrainConfig` of the training flags
    (:func:`add_training_options`) with ``seed``; ``kind`` / ``ucfg``: the uncertainty type
    and configuration if already resolved (:func:`uncertainty_config`)."""
    from dataclasses import replace

    from gemsmpc.models.prediction import PredictionConfig
    from gemsmpc.models.training import TrainConfig

    if kind is None:
        kind, ucfg = uncertainty_config(args)
    pcfg = PredictionConfig()
    if args.epochs_fhat is not None:
        pcfg = replace(pcfg, epochs=args.epochs_fhat)
    return TrainConfig(seed=seed, prediction=pcfg, uncertainty=kind, uncertainty_config=ucfg)


def variant_configs(args: argparse.Namespace, kinds: Any, system: Any) -> dict[str, Any]:
    """{type: configuration or None (its default)} of the variants `kinds` under the
    training flags: --epochs-uncertainty sets the variants' epochs too (a short job trains
    all short), --truth-states the truth ceiling's states."""
    from dataclasses import replace

    from gemsmpc.models.uncertainty import get_type

    chosen = {k: (None if args.epochs_uncertainty is None else
                  replace(get_type(k).default_config(), epochs=args.epochs_uncertainty,
                          latent_dim=system.dims.n_w))
              for k in kinds}
    if getattr(args, "truth_states", None) is not None and "truth" in chosen:
        base = chosen["truth"] or replace(get_type("truth").default_config(),
                                          latent_dim=system.dims.n_w)
        chosen["truth"] = _truth_states(base, args)
    return chosen


def train_dataset(ds: Any, args: argparse.Namespace, t_start: float | None = None) -> int:
    """Train, evaluate and write the files of `gemsmpc train` for the data set ``ds`` (any
    object with the arrays of :class:`gemsmpc.models.training.DatasetLike`) and the parsed
    flags ``args`` (``args.system``: the System; its data must be that system's)."""
    from gemsmpc.models.evaluation import (
        EvaluationConfig,
        evaluate_models,
        format_table,
        row_name,
    )
    from gemsmpc.models.io import save_models
    from gemsmpc.models.parallel import default_workers
    from gemsmpc.models.training import train_models

    t_start = time.perf_counter() if t_start is None else t_start
    kind, ucfg, variant_kinds = check_args(args)
    system = _system(args)
    progress = not args.no_progress
    out: Path = args.out

    cfg = train_config(args, args.seed, kind, ucfg)
    chosen = variant_configs(args, variant_kinds, system)
    workers = getattr(args, "workers", None) or default_workers()

    t0 = time.perf_counter()
    models = train_models(ds, cfg, progress=progress, system=system, variants=chosen,
                          workers=workers)
    t_train = time.perf_counter() - t0
    tm = models.info["training"]["timings"]
    t_variants = sum(tm.get("variants_s", {}).values())

    t0 = time.perf_counter()
    ecfg = EvaluationConfig(n_samples=args.eval_samples, seed=args.seed)
    evaluation = evaluate_models(models, ds, None, ecfg, progress=progress,
                                 others={row_name(k): m.uncertainty
                                         for k, m in models.variants.items()},
                                 workers=workers)
    t_eval = time.perf_counter() - t0

    s = evaluation.summary
    metrics = models.info["metrics"]
    if "noise_floor_rmse" in s["prediction"]:
        metrics["prediction_noise_floor_rmse"] = s["prediction"]["noise_floor_rmse"]
        metrics["prediction_model_error_rmse"] = s["prediction"]["model_error_rmse"]
    metrics["evaluation"] = {
        "file": EVALUATION_NAME,
        "marginal_mmd2": {k: r["mmd2"] for k, r in s["marginal"]["models"].items()},
    }
    if "done_criterion" in s:  # the true law's protocol (the virtual engine)
        metrics["evaluation"].update({
            "done_criterion": s["done_criterion"],
            "fidelity_passed": {k: f["passed"] for k, f in s["fidelity"].items()},
            "visit_weighted_energy": s["visit_weighted_energy"]["models"],
        })
    models.info["training"]["timings"]["evaluation_s"] = t_eval
    out.mkdir(parents=True, exist_ok=True)
    json_path = save_models(models, out)
    s["timings"] = {"training_s": t_train, "variants_s": t_variants, "evaluation_s": t_eval}

    t0 = time.perf_counter()
    figures = []
    if not args.no_plots:
        from gemsmpc.report.model_figures import plot_all

        figures = plot_all(evaluation, models.info, out, system=system)
    t_plots = time.perf_counter() - t0
    s["timings"]["plots_s"] = t_plots
    s["timings"]["total_s"] = time.perf_counter() - t_start
    s["models_file"] = str(json_path.name)
    atomic_write_text(out / EVALUATION_NAME,
                       json.dumps(jsonable(s), indent=2, allow_nan=False) + "\n")

    print(format_table(s))
    tm = models.info["training"]["timings"]
    print(f"timings: f̂ {tm['prediction_s']:.1f} s, uncertainty ({kind}) "
          f"{tm['uncertainty_s']:.1f} s, evaluation "
          f"{t_eval:.1f} s, figures {t_plots:.1f} s, total {s['timings']['total_s']:.1f} s")
    if variant_kinds:
        side = (f", beside it on {workers} processes: {tm['uncertainty_and_variants_s']:.1f} s "
                "for all" if "uncertainty_and_variants_s" in tm and workers > 1 else "")
        print(f"variants: {', '.join(variant_kinds)} on the same f̂ ({t_variants:.1f} s of "
              f"training{side})")
    print(f"wrote    {json_path}, {out / 'weights.npz'}, {out / EVALUATION_NAME}")
    for k in variant_kinds:
        print(f"         {out / 'variants' / k}")
    for f in figures:
        print(f"         {f}")
    return 0
