"""`gemsmpc data`: run the excitation campaign, write the dataset and its figures."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least
from gemsmpc.plant.campaign import MIN_CYCLES

# Settings that change the data: an existing dataset with other values is not overwritten
# without --force.
_SETTING_KEYS = ("seed", "n_cycles", "engine_version", "schema_version")
_FILTER_KEYS = ("safety_cycles", "triggers")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "data",
        help="run the excitation campaign on the system's plant and write the dataset",
        description=(
            "Run the excitation campaign (with safety filter) of a data-collection design "
            "(--design, default APRBS) on the plant of --system (default: the virtual HCCI "
            "engine), write DIR/campaign.parquet + DIR/metadata.json and the data figures "
            "(PNG)."
        ),
    )
    from gemsmpc.plant.designs import DEFAULT_DESIGN, DESIGNS

    # checked in run(), not by argparse choices: a bad name is then one error line
    p.add_argument(
        "--design",
        default=DEFAULT_DESIGN,
        metavar="NAME",
        help=f"data-collection design (default {DEFAULT_DESIGN}): "
        + "; ".join(f"{d.name} = {d.help}" for d in DESIGNS.values()),
    )
    p.add_argument(
        "--design-option",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="an option of the design (repeatable): "
        + "; ".join(f"{d.name}: " + ", ".join(f"{k} (default {o.default}): {o.help}"
                                              for k, o in d.options.items())
                    for d in DESIGNS.values() if d.options),
    )
    p.add_argument(
        "--models",
        type=Path,
        default=None,
        metavar="DIR",
        help="the first model of a design that needs one (closed-loop): a models directory "
        "of `gemsmpc train` (as `gemsmpc study --models`)",
    )
    p.add_argument(
        "--cycles",
        type=int_at_least(MIN_CYCLES),
        default=50_000,
        metavar="N",
        help=f"number of records (default 50000, at least {MIN_CYCLES})",
    )
    p.add_argument(
        "--seed",
        type=int_at_least(0),
        default=0,
        metavar="S",
        help="seed of all randomness (default 0)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/data"),
        metavar="DIR",
        help="output directory (default results/data)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite an existing dataset made with different settings",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _check_existing(out: Path, wanted: dict[str, Any], force: bool) -> str | None:
    """Refuse (ValueError) to replace a dataset made with other settings unless ``force``.

    Returns a note for the summary, or None if there is nothing to replace.
    """
    from gemsmpc.plant.dataset import METADATA_NAME, PARQUET_NAME, DatasetError, read_metadata
    from gemsmpc.plant.designs import design_key

    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if not ((out / PARQUET_NAME).exists() or (out / METADATA_NAME).exists()):
        return None
    try:
        meta = read_metadata(out)
        have = {k: meta.get(k) for k in _SETTING_KEYS}
        have.update({k: meta.get("settings", {}).get(k) for k in _FILTER_KEYS})
        rec = meta.get("system")
        have["system"] = (f"{rec.get('name')} (digest {str(rec.get('digest'))[:12]})"
                          if isinstance(rec, dict) else None)
        have["design"] = design_key(meta)
    except DatasetError as exc:
        if force:
            return f"replaced an unreadable dataset ({exc})"
        raise ValueError(
            f"{out} holds a dataset whose metadata cannot be read ({exc}); "
            "use --force to overwrite it"
        ) from exc
    diff = {k: (have[k], wanted[k]) for k in wanted if have.get(k) != wanted[k]}
    if not diff:
        return "regenerated an existing dataset with identical settings"
    text = ", ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in diff.items())
    if not force:
        raise ValueError(
            f"{out} already holds a dataset with different settings ({text}); "
            "use --force to overwrite it or choose another --out"
        )
    return f"overwrote a dataset with different settings ({text})"


def run(args: argparse.Namespace) -> int:
    from gemsmpc.plant.campaign import failure_count_key, failure_name, run_campaign
    from gemsmpc.plant.coverage import brief_line, write_coverage
    from gemsmpc.plant.dataset import SCHEMA_VERSION, load_dataset, update_generation, write_dataset
    from gemsmpc.plant.designs import check_request, design_text, parse_option_args
    from gemsmpc.report.data_figures import unit_text
    from gemsmpc.system import load_system

    t_start = time.perf_counter()
    system = load_system(getattr(args, "system", None))
    # the design, its options and --models are checked before any work
    design, options = check_request(args.design, parse_option_args(args.design_option),
                                    args.models is not None)
    models_sha = None
    if args.models is not None:
        from gemsmpc.models.io import models_hash

        models_sha = models_hash(args.models)  # FileNotFoundError names a missing directory
    plant = system.make_plant()
    out: Path = args.out
    cp = system.campaign
    wanted = {
        "seed": args.seed,
        "n_cycles": args.cycles,
        "engine_version": system.version,
        "schema_version": SCHEMA_VERSION,
        "safety_cycles": cp.safety_cycles,
        "triggers": [{k: v for k, v in (("state", t.state), ("below", t.below),
                                        ("above", t.above)) if v is not None}
                     for t in cp.triggers],
        "system": f"{system.name} (digest {system.digest()[:12]})",
        "design": design_text(design.name, options, models_sha),
    }
    note = _check_existing(out, wanted, args.force)

    campaign = run_campaign(
        args.cycles, args.seed, progress=not args.no_progress, system=system, plant=plant,
        design=design.name, design_options=options, models=args.models,
    )
    t_write = time.perf_counter()
    meta = write_dataset(campaign, out)
    t_written = time.perf_counter()

    pngs: list[Path] = []
    ds = load_dataset(out, system=system)
    if args.no_plots:
        from gemsmpc.report import data_figures as plots

        # Figures of an earlier run would no longer match the data.
        for name in (plots.TIMESERIES_NAME, plots.HISTOGRAMS_NAME, plots.RESIDUALS_NAME):
            (out / name).unlink(missing_ok=True)
    else:
        from gemsmpc.report.data_figures import plot_all

        pngs = plot_all(ds, out, plant=plant)
    t_plots = time.perf_counter()
    report, cov_files = write_coverage(ds, out, plots=not args.no_plots, system=system)
    t_end = time.perf_counter()
    timing = {
        "campaign_s": round(campaign.wall_time_s, 3),
        "write_s": round(t_written - t_write, 3),
        "plots_s": round(t_plots - t_written, 3),
        "coverage_s": round(t_end - t_plots, 3),
        "total_s": round(t_end - t_start, 3),
    }
    update_generation(out, command="gemsmpc data", timing=timing, plots=[p.name for p in pngs],
                      coverage=[p.name for p in cov_files])

    c = meta["counts"]
    sp = meta["split"]
    fname = failure_name(system)
    fcount = failure_count_key(system)
    labels = dict(zip(system.state_names, system.state_labels, strict=True))
    units = dict(zip(system.state_names, system.state_units, strict=True))
    triggers = " / ".join(
        [f"{c[fname + '_triggers']} {fname}"]
        + [f"{c[t.state + '_triggers']} {labels[t.state]}" for t in cp.triggers]
    )
    lines = [
        f"gemsmpc data: {campaign.n_cycles} cycles, seed {campaign.seed}, "
        f"system {system.name} {system.version}",
        f"  wall time     {timing['total_s']:.2f} s (campaign {timing['campaign_s']:.2f} s, "
        f"write {timing['write_s']:.2f} s, plots {timing['plots_s']:.2f} s)",
        f"  design        {_design_line(meta)}",
        f"  {fcount:<13} {c[fcount]}",
        f"  safety        {c['safety_interventions']} interventions "
        f"({triggers} triggers), {c['safety_records']} records at u_safe",
        f"  split         {sp['n_train']} train / {sp['n_test']} test (time-ordered)",
    ]
    for op in meta["operating_point_counts"]:
        where = ", ".join(f"{op[s]:g} {unit_text(units[s])}".rstrip()
                          for s in cp.operating_states)
        tol = "/".join(f"±{op['tol_' + s]:g}" for s in cp.operating_states)
        lines.append(
            f"  near ({where}) {tol}: {op['count']} records "
            f"({op['train']} train, {op['test']} test)"
        )
    lines.append(f"  coverage      {brief_line(report)}")
    lines.append(f"  wrote         {out / 'campaign.parquet'}, {out / 'metadata.json'}")
    for p in (*pngs, *cov_files):
        lines.append(f"                {p}")
    if note:
        lines.append(f"  note          {note}")
    print("\n".join(lines), file=sys.stdout)
    for w in report["warnings"]:
        print(f"gemsmpc data: warning: {w}", file=sys.stderr)
    dc = meta["design"].get("counts", {})
    if dc.get("solve_exceptions"):
        # such records hold the controller's previous input (plus dither): say how many
        first = meta["design"].get("first_exception")
        print(f"gemsmpc data: warning: {dc['solve_exceptions']} of {dc['solves']} "
              f"controller solves of the {design.name} design raised (each kept the previous "
              f"input and ended its reference row), the first: {first}", file=sys.stderr)
    return 0


def _design_line(meta: dict[str, Any]) -> str:
    """The summary's design line: name, options, the budget when earlier cycles count."""
    rec = meta["design"]
    opts = ", ".join(f"{k}={v}" for k, v in rec["options"].items())
    text = rec["name"] + (f" ({opts})" if opts else "")
    budget = meta.get("budget_cycles_total")
    if budget != meta["n_cycles"]:
        first = rec.get("first_model", {})
        text += (f"; budget {budget} cycles incl. the first model's "
                 f"{first.get('data_budget_cycles_total')}")
    counts = rec.get("counts")
    if counts:
        text += "; " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in counts.items())
    return text
