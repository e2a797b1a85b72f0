"""`gemsmpc train`: fit f̂, the WAE and the Gaussian residual model, evaluate, write files."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least
from gemsmpc.fileio import atomic_write_text
from gemsmpc.models.networks import ACTIVATIONS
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
            "Fit the normalisation, the prediction model f̂, the WAE uncertainty model and the "
            "Gaussian residual model on the training split of DIR (written by `gemsmpc data`), "
            "evaluate them against the test data and the virtual engine's true residual law, "
            "and write models.json, weights.npz, evaluation.json and figures to --out."
        ),
    )
    p.add_argument("--data", type=Path, required=True, metavar="DIR", help="dataset directory")
    p.add_argument("--out", type=Path, default=Path("results/models"), metavar="DIR",
                   help="output directory (default results/models)")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="S",
                   help="seed of training and evaluation (default 0)")
    p.add_argument("--epochs-fhat", type=int_at_least(1), default=None, metavar="N",
                   help="f̂ training epochs (default 120)")
    p.add_argument("--epochs-wae", type=int_at_least(1), default=None, metavar="N",
                   help="WAE training epochs (default 15, the paper's)")
    p.add_argument("--decoder-activation", choices=[a for a in ACTIVATIONS if a != "identity"],
                   default=None,
                   help=f"WAE decoder hidden activation (default {WaeConfig.decoder_activation})")
    p.add_argument("--encoder-input", choices=("y", "yx"), default="y",
                   help="WAE encoder Q(W|Y) (y, default: the paper) or Q(W|Y,X) (yx)")
    p.add_argument("--latent-mmd", choices=LATENT_MMD, default=None,
                   help="latent MMD on w alone (marginal, default: the paper) or on the "
                        "pairs (w, x) (joint)")
    p.add_argument("--eval-samples", type=int_at_least(100), default=10_000, metavar="N",
                   help="samples per conditional state in the evaluation (default 10000)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from gemsmpc.models.evaluation import EvaluationConfig, evaluate_models, format_table
    from gemsmpc.models.io import _jsonable, save_models
    from gemsmpc.models.prediction import PredictionConfig
    from gemsmpc.models.training import TrainConfig, train_models
    from gemsmpc.plant.dataset import load_dataset
    from gemsmpc.plant.engine import VirtualEngine

    t_start = time.perf_counter()
    progress = not args.no_progress
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    from gemsmpc.limits import check_memory

    check_memory(
        float(args.eval_samples) * BYTES_PER_EVAL_SAMPLE,
        f"an evaluation with {args.eval_samples} samples per state (--eval-samples)",
        "choose fewer samples",
    )
    ds = load_dataset(args.data)

    pcfg = PredictionConfig()
    if args.epochs_fhat is not None:
        pcfg = replace(pcfg, epochs=args.epochs_fhat)
    wcfg = replace(WaeConfig(), encoder_conditioning=args.encoder_input == "yx")
    if args.decoder_activation is not None:
        wcfg = replace(wcfg, decoder_activation=args.decoder_activation)
    if args.epochs_wae is not None:
        wcfg = replace(wcfg, epochs=args.epochs_wae)
    if args.latent_mmd is not None:
        wcfg = replace(wcfg, latent_mmd=args.latent_mmd)
    cfg = TrainConfig(seed=args.seed, prediction=pcfg, wae=wcfg)

    t0 = time.perf_counter()
    models = train_models(ds, cfg, progress=progress)
    t_train = time.perf_counter() - t0

    t0 = time.perf_counter()
    ecfg = EvaluationConfig(n_samples=args.eval_samples, seed=args.seed)
    evaluation = evaluate_models(models, ds, VirtualEngine(), ecfg, progress=progress)
    t_eval = time.perf_counter() - t0

    s = evaluation.summary
    models.info["metrics"]["prediction_noise_floor_rmse"] = s["prediction"]["noise_floor_rmse"]
    models.info["metrics"]["prediction_model_error_rmse"] = s["prediction"]["model_error_rmse"]
    models.info["metrics"]["evaluation"] = {
        "file": EVALUATION_NAME,
        "marginal_mmd2": {k: r["mmd2"] for k, r in s["marginal"]["models"].items()},
        "done_criterion": s["done_criterion"],
    }
    models.info["training"]["timings"]["evaluation_s"] = t_eval
    out.mkdir(parents=True, exist_ok=True)
    json_path = save_models(models, out)
    s["timings"] = {"training_s": t_train, "evaluation_s": t_eval}

    t0 = time.perf_counter()
    figures = []
    if not args.no_plots:
        from gemsmpc.report.model_figures import plot_all

        figures = plot_all(evaluation, models.info, out)
    t_plots = time.perf_counter() - t0
    s["timings"]["plots_s"] = t_plots
    s["timings"]["total_s"] = time.perf_counter() - t_start
    s["models_file"] = str(json_path.name)
    atomic_write_text(out / EVALUATION_NAME,
                       json.dumps(_jsonable(s), indent=2, allow_nan=False) + "\n")

    print(format_table(s))
    tm = models.info["training"]["timings"]
    print(f"timings: f̂ {tm['prediction_s']:.1f} s, WAE {tm['wae_s']:.1f} s, evaluation "
          f"{t_eval:.1f} s, figures {t_plots:.1f} s, total {s['timings']['total_s']:.1f} s")
    print(f"wrote    {json_path}, {out / 'weights.npz'}, {out / EVALUATION_NAME}")
    for f in figures:
        print(f"         {f}")
    return 0
