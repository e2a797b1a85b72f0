"""The study report: figures, our tables with CIs beside the paper's, solve times.

`build_report(study_dir, out_dir)` writes `report.md` (images relative), `report.html`
(self-contained: images embedded as base64) and the PNG figures into `out_dir`, and copies
the uncertainty-model figures of the models directory (if any) into `out_dir/models/`.
The paper's numbers are quoted as "measured on the paper's engine": context, not targets.
"""

from __future__ import annotations

import base64
import html
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.checks import is_int
from gemsmpc.controllers.table import TABLE, label
from gemsmpc.experiments.metrics import CYCLE_TIME_S
from gemsmpc.experiments.storage import SUMMARY, load_runs, read_manifest
from gemsmpc.experiments.summary import SUMMARY_VERSION, controller_arrays, summarize
from gemsmpc.fileio import atomic_write
from gemsmpc.platform import describe

#: The paper's Tables teble:variance and teble:mean (its engine, its hardware).
PAPER_TABLE: dict[str, dict[str, float]] = {
    "nmpc": {
        "ca50_variance": 5.6541,
        "share_ca50_ge_13": 0.0217,
        "share_ca50_le_2": 0.00017,
        "rmse_ca50": 1.1410,
        "rmse_imep": 0.0933,
    },
    "gaussian": {
        "ca50_variance": 5.1725,
        "share_ca50_ge_13": 0.0102,
        "share_ca50_le_2": 0.0032,
        "rmse_ca50": 0.9141,
        "rmse_imep": 0.0788,
    },
    "pc": {
        "ca50_variance": 5.2215,
        "share_ca50_ge_13": 0.00017,
        "share_ca50_le_2": 0.0068,
        "rmse_ca50": 0.5632,
        "rmse_imep": 0.0964,
    },
    "gem": {
        "ca50_variance": 3.7025,
        "share_ca50_ge_13": 0.001,
        "share_ca50_le_2": 0.0042,
        "rmse_ca50": 0.3738,
        "rmse_imep": 0.0580,
    },
}
PAPER_GEM_SOLVE_TIME_S = 1.25
PAPER_LABEL = "measured on the paper's engine"

_METRIC_LABELS = {
    "ca50_variance": ("CA50 variance [°CA²]", False),
    "share_ca50_ge_13": ("share CA50 ≥ 13", True),
    "share_ca50_le_2": ("share CA50 ≤ 2", True),
    "rmse_ca50": ("RMSE CA50 [°CA]", False),
    "rmse_imep": ("RMSE IMEP [bar]", False),
}


# -- a tiny document model rendered to Markdown and to HTML -------------------------------------


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Para:
    text: str


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]


@dataclass
class Image:
    path: str  # relative to the report directory
    caption: str


Block = Heading | Para | Table | Image


def render_markdown(blocks: list[Block]) -> str:
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out.append(f"{'#' * b.level} {b.text}\n")
        elif isinstance(b, Para):
            out.append(b.text + "\n")
        elif isinstance(b, Table):
            out.append("| " + " | ".join(b.header) + " |")
            out.append("|" + "|".join("---" for _ in b.header) + "|")
            out.extend("| " + " | ".join(r) + " |" for r in b.rows)
            out.append("")
        elif isinstance(b, Image):
            out.append(f"![{b.caption}]({b.path})\n\n*{b.caption}*\n")
    return "\n".join(out)


def render_html(blocks: list[Block], root: Path, title: str) -> str:
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
        "padding:3px 8px;text-align:right}th{background:#eee}td:first-child{text-align:left}"
        "img{max-width:100%}figcaption{font-style:italic;color:#444}</style>",
        "</head><body>",
    ]
    for b in blocks:
        if isinstance(b, Heading):
            parts.append(f"<h{b.level}>{html.escape(b.text)}</h{b.level}>")
        elif isinstance(b, Para):
            parts.append(f"<p>{_inline_html(b.text)}</p>")
        elif isinstance(b, Table):
            parts.append(
                "<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in b.header) + "</tr>"
            )
            for r in b.rows:
                parts.append("<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) + "</tr>")
            parts.append("</table>")
        elif isinstance(b, Image):
            data = base64.b64encode((root / b.path).read_bytes()).decode()
            parts.append(
                f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(b.caption)}">'
                f"<figcaption>{html.escape(b.caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _inline_html(text: str) -> str:
    """Escape, then the two bits of inline Markdown the report uses: **bold** and `code`."""
    import re

    t = html.escape(text)
    t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", t)


# -- formatting -------------------------------------------------------------------------------


def _fmt(value: float | None, share: bool) -> str:
    if value is None:
        return "—"
    return f"{100 * value:.3g} %" if share else f"{value:.4g}"


def _fmt_ci(ci: list[float] | None, share: bool) -> str:
    if not ci or ci[0] is None:
        return "—"
    return f"[{_fmt(ci[0], share)}, {_fmt(ci[1], share)}]"


def _name(c: str) -> str:
    return label(c)


def _metric_table(summary: dict[str, Any], metrics: list[str]) -> Table:
    header = ["controller"]
    for m in metrics:
        label = _METRIC_LABELS[m][0]
        header += [f"{label}: ours", "95 % CI", f"{label}: paper"]
    rows = []
    for c, entry in summary["controllers"].items():
        row = [_name(c)]
        for m in metrics:
            share = _METRIC_LABELS[m][1]
            paper = PAPER_TABLE.get(c, {}).get(m)
            row += [
                _fmt(entry[m], share),
                _fmt_ci(entry.get("ci95", {}).get(m), share),
                _fmt(paper, share),
            ]
        rows.append(row)
    return Table(header, rows)


def _paired_table(summary: dict[str, Any]) -> Table | None:
    rows = []
    metrics = list(_METRIC_LABELS)
    ref = summary["study"].get("paired_reference", "gem")
    for c, entry in summary["controllers"].items():
        d = entry.get(f"paired_difference_vs_{ref}")
        if not d:
            continue
        row = [f"{_name(c)} − {_name(ref)} ({d['runs']} paired runs)"]
        for m in metrics:
            share = _METRIC_LABELS[m][1]
            row.append(f"{_fmt(d[m]['mean'], share)} {_fmt_ci(d[m].get('ci95'), share)}")
        rows.append(row)
    if not rows:
        return None
    return Table(["difference"] + [_METRIC_LABELS[m][0] for m in metrics], rows)


def _ablation_table(summary: dict[str, Any]) -> Table | None:
    """room and gain_realised (gemsmpc.experiments.ablation), or None without them."""
    room = summary.get("room")
    if not room:
        return None
    metrics = [m for m in ("ca50_variance", "share_ca50_ge_13") if m in room]
    header = ["", *[_METRIC_LABELS[m][0] for m in metrics]]
    rows = [["room: NMPC − best truth-ceiling row"] + [
        f"{_fmt(room[m]['value'], _METRIC_LABELS[m][1])} "
        f"{_fmt_ci(room[m].get('ci95'), _METRIC_LABELS[m][1])} "
        f"({_name(room[m]['best_ceiling_row'])})" for m in metrics]]
    for c, g in summary.get("gain_realised", {}).items():
        rows.append([f"share of the room realised: {_name(c)}"] + [
            f"{_fmt(g[m]['value'], False)} {_fmt_ci(g[m].get('ci95'), False)}"
            for m in metrics])
    return Table(header, rows)


def _segment_table(summary: dict[str, Any]) -> Table:
    header = [
        "controller",
        "cycles",
        "IMEP ref [bar]",
        "mean CA50",
        "CA50 variance",
        "share ≥ 13",
        "share ≤ 2",
        "RMSE CA50",
        "mean IMEP",
        "RMSE IMEP",
    ]
    rows = []
    for c, e in summary["controllers"].items():
        for seg in e.get("per_segment", []):
            rows.append(
                [
                    _name(c),
                    f"{seg['cycles'][0]}–{seg['cycles'][1]}",
                    f"{seg['ref_imep']:g}",
                    f"{seg['mean_ca50']:.3f}",
                    f"{seg['ca50_variance']:.3f}",
                    _fmt(seg["share_ca50_ge_13"], True),
                    _fmt(seg["share_ca50_le_2"], True),
                    f"{seg['rmse_ca50']:.4f}",
                    f"{seg['mean_imep']:.4f}",
                    f"{seg['rmse_imep']:.4f}",
                ]
            )
    return Table(header, rows)


def _timing_table(summary: dict[str, Any]) -> Table:
    header = [
        "controller",
        "mean [ms]",
        "median [ms]",
        "p95 [ms]",
        "max [ms]",
        f"≤ {1e3 * CYCLE_TIME_S:.0f} ms",
        "paper's GEM-SMPC 1.25 s / mean",
        "iterations mean / median",
        "failures",
        "fallbacks",
        "slack active",
        "misfires",
        "solves",
    ]
    rows = []
    for c, e in summary["controllers"].items():
        t = e["solve_time_s"]
        it = e["iterations"]
        its = "—" if it["mean"] is None else f"{it['mean']:.1f} / {it['median']:.0f}"
        rows.append(
            [
                _name(c),
                f"{1e3 * t['mean']:.2f}",
                f"{1e3 * t['median']:.2f}",
                f"{1e3 * t['p95']:.2f}",
                f"{1e3 * t['max']:.1f}",
                f"{100 * t['share_within_cycle']:.1f} %",
                f"{PAPER_GEM_SOLVE_TIME_S / t['mean']:.0f}× faster" if t["mean"] > 0 else "—",
                its,
                str(e["failures"]),
                str(e["fallbacks"]),
                f"{100 * e['slack_active_share']:.2f} %",
                str(e["misfires"]),
                str(e["solves"]),
            ]
        )
    return Table(header, rows)


def _plan_check_table(summary: dict[str, Any]) -> Table | None:
    """The plan check of the sample controllers (summary key `plan_check`), or None."""
    header = [
        "controller",
        "checked cycles",
        "OCP objective (median)",
        "Monte Carlo (median)",
        "|OCP − MC| median / p95",
        "relative median / p95",
        "within 10 % or 0.01",
        "within 25 % or 0.01",
        "sample inputs outside the box: median / p95",
        "under the policy (MC): median",
        "smallest weight",
    ]
    rows = []
    for c, e in summary["controllers"].items():
        k = e.get("plan_check")
        if not k:
            continue
        rows.append(
            [
                _name(c),
                str(k["cycles"]),
                f"{k['ocp_objective']['median']:.4g}",
                f"{k['mc_objective']['median']:.4g}",
                f"{k['abs_error']['median']:.3g} / {k['abs_error']['p95']:.3g}",
                f"{100 * k['rel_error']['median']:.2f} % / {100 * k['rel_error']['p95']:.2f} %",
                f"{100 * k['within_0.1_or_0.01']:.1f} %",
                f"{100 * k['within_0.25_or_0.01']:.1f} %",
                f"{100 * k['u_out_share']['median']:.2f} % / "
                f"{100 * k['u_out_share']['p95']:.2f} %",
                f"{100 * k['u_out_share_mc']['median']:.2f} %",
                f"{k['min_weight']:.3g}",
            ]
        )
    return Table(header, rows) if rows else None
def _policy_blocks(summary: dict[str, Any]) -> list[Any]:
    """Decision times of the learned policies without their guard's hand-overs (docs/policy.md);
    nothing when the study has no policy controller."""
    rows = []
    for c, e in summary["controllers"].items():
        tp = e.get("solve_time_s_policy")
        if tp is None or not tp.get("decisions"):
            continue
        rows.append([
            _name(c), str(tp["decisions"]), f"{1e6 * tp['median']:.1f}",
            f"{1e6 * tp['p95']:.1f}", f"{1e6 * tp['p99']:.1f}", f"{1e6 * tp['max']:.0f}",
            str(e["guard_fallbacks"]),
        ])
    if not rows:
        return []
    header = ["controller", "policy decisions", "median [µs]", "p95 [µs]", "p99 [µs]",
              "max [µs]", "guard hand-overs"]
    return [
        Para("Learned policies: the time of the decisions the policy made itself; the guard's "
             "hand-overs (to exact GEM-SMPC, solved cold) are counted separately and are in "
             "the table above."),
        Table(header, rows),
    ]


# -- the report ---------------------------------------------------------------------------------


def _load_or_summarize(study_dir: Path, n_boot: int) -> dict[str, Any]:
    """summary.json if it matches the study's finished runs, else a fresh summary (also
    when summary.json is unreadable or its `summary_version` is not the integer
    `SUMMARY_VERSION`)."""
    path = study_dir / SUMMARY
    manifest = read_manifest(study_dir)
    try:
        s = json.loads(path.read_text()) if path.exists() else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        s = None  # unreadable: recomputed below
    if isinstance(s, dict) and isinstance(s.get("study"), dict):
        tables = load_runs(study_dir)
        study = s["study"]
        fresh = (
            is_int(study.get("summary_version"))  # 2.0 or true is not a summary version
            and study.get("summary_version") == SUMMARY_VERSION
            and study.get("settings_digest") == manifest["settings_digest"]
            and {c: e["runs"] for c, e in s.get("controllers", {}).items()}
            == {c: len(set(t.column("run").to_pylist())) for c, t in tables.items()}
        )
        if fresh and s["study"]["bootstrap"]["resamples"] == n_boot:
            return s  # type: ignore[no-any-return]
    return summarize(study_dir, n_boot=n_boot, write=True)


def _predicted_distributions(
    study_dir: Path,
    out: Path,
    settings: dict[str, Any],
    models_dir: str | Path | None,
    tables: dict[str, Any],
) -> list[Block]:
    """The figure of predicted distributions at one cycle of run 0 (replayed with the models;
    `gemsmpc.report.plans`), or a note why there is none."""
    from gemsmpc.controllers.table import entry
    from gemsmpc.experiments.protocol import StudySettings
    from gemsmpc.report.plans import replay_cycle, replay_plans
    from gemsmpc.report.study_figures import plot_predicted_distributions

    st = StudySettings.from_json(settings)
    head = Heading("Predicted distributions (one cycle)")
    if not any(n in tables and entry(n).needs_models for n in st.controllers):
        return []  # baselines only: nothing is planned
    if models_dir is None or not (Path(models_dir) / "models.json").is_file():
        return [head, Para("No models directory with models.json: the plans cannot be replayed.")]
    recorded = {}
    for name, t in tables.items():
        grid = controller_arrays(t, st.cycles)
        if 0 in grid["runs"]:
            run = t.filter(t.column("run").to_numpy() == 0).sort_by("cycle")
            recorded[name] = np.column_stack(
                [run.column(c).to_numpy() for c in ("ca50_meas", "imep_meas", "dpmax_meas")]
            )
    k = replay_cycle(st)
    plans = replay_plans(st, models_dir, recorded, k)
    if not plans:
        return []
    plot_predicted_distributions(plans, k, out / "predicted_distributions.png")
    same = [n for n, p in plans.items() if p.state_matches]
    note = (
        "the replayed state equals the recorded one for every controller"
        if len(same) == len(plans)
        else "the replayed state differs from the recorded one for "
        + ", ".join(_name(n) for n in plans if n not in same)
        + " (another machine or package version: the plan shown is that of the replay)"
    )
    return [
        head,
        Para(
            f"The plans of cycle {k} of run 0, replayed from the study's models and settings "
            f"({note}). Per controller and predicted step: the OCP's samples of the state "
            "(marker area ∝ expectation weight; NMPC and Gaussian SMPC have none), a Monte "
            "Carlo cloud of the same policy (grey), the predicted mean and its 2σ ellipse, "
            "the reference."
        ),
        Image("predicted_distributions.png", f"Predicted distributions at cycle {k} of run 0."),
    ]


def copy_model_figures(models_dir: Path | None, out_dir: Path) -> list[Path]:
    """Copy the models directory's PNG figures into out_dir/models/; their new paths."""
    if models_dir is None or not Path(models_dir).is_dir():
        return []
    copied = []
    for src in sorted(Path(models_dir).rglob("*.png")):
        dst = out_dir / "models" / src.relative_to(models_dir)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        copied.append(dst)
    return copied


def build_report(
    study_dir: str | Path,
    out_dir: str | Path,
    models_dir: str | Path | None = None,
    n_boot: int = 2000,
) -> Path:
    """Write report.md, report.html and the figures into out_dir; returns report.md's path.

    `models_dir` defaults to the one recorded in the study manifest.

    # Errors
    FileNotFoundError if study_dir is not a study; ValueError if it has no finished run.
    """
    from gemsmpc.report.study_figures import (
        plot_ca50_trajectories,
        plot_mean_trajectories,
        plot_solve_times,
        plot_tradeoff,
    )

    study_dir, out = Path(study_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(study_dir)
    settings = manifest["settings"]
    summary = _load_or_summarize(study_dir, n_boot)
    tables = load_runs(study_dir)
    arrays = {c: controller_arrays(t, int(settings["cycles"])) for c, t in tables.items()}
    plot_ca50_trajectories(arrays, out / "ca50_trajectories.png")
    plot_mean_trajectories(arrays, out / "mean_trajectories.png")
    plot_solve_times(arrays, out / "solve_times.png")
    plot_tradeoff(summary, out / "tradeoff.png")
    mdir = models_dir if models_dir is not None else manifest.get("models_dir")
    model_figs = copy_model_figures(Path(mdir) if mdir else None, out)

    runs = {c: e["runs"] for c, e in summary["controllers"].items()}
    complete = summary["study"]["complete"]
    refs = ", ".join(f"{v:g}" for v in settings["imep_refs"])
    blocks: list[Block] = [
        Heading("GEM-SMPC closed-loop study", 1),
        Para(
            f"Plant: `{settings['plant']}` (version {manifest.get('plant_version')}). "
            f"{settings['cycles']} cycles per run; CA50 reference {settings['ca50_ref']:g} °CA; "
            f"IMEP reference {refs} bar, each for {settings['segment']} cycles. Runs per "
            f"controller: {', '.join(f'{_name(c)} {n}' for c, n in runs.items())} of "
            f"{settings['runs']}{'' if complete else ' (study incomplete: partial results)'}. "
            f"Study seed {settings['seed']}; run r's plant noise is the same for every "
            "controller (paired comparison). Start: "
            + (
                "the engine's steady state under the trim input of the first reference."
                if settings["start"] == "trim"
                else "the engine's steady state under the safe input."
            )
        ),
        Para(
            f"Computed on: {describe(manifest.get('platform'))} (the machine that created the "
            f"study; settings digest `{manifest['settings_digest'][:12]}`). Solve times hold "
            "for that machine; the last bits of every number hold for the same installed "
            "packages on the same instruction set."
        ),
    ]
    others = [c for c in summary["controllers"] if c in TABLE and not TABLE[c].paper]
    if others:
        blocks.append(Para(
            "Not methods of the paper: "
            + "; ".join(f"**{_name(c)}**: {TABLE[c].help}" for c in others)
            + "."
        ))
    blocks += [
        Para(
            "Confidence intervals: 95 % BCa bootstrap over runs "
            f"({summary['study']['bootstrap']['resamples']} resamples, seeded). Paper columns "
            f"are **{PAPER_LABEL}** (its data-driven plant and hardware): context, not targets; "
            "the virtual engine is another plant, so only the ranking and orders of magnitude "
            "are comparable."
        ),
        Heading("CA50 variance and constraint violations (paper: Table teble:variance)"),
        _metric_table(summary, ["ca50_variance", "share_ca50_ge_13", "share_ca50_le_2"]),
        Heading("Mean tracking (paper: Table teble:mean)"),
        Para("RMSE over cycles of the run-mean trajectory against the reference."),
        _metric_table(summary, ["rmse_ca50", "rmse_imep"]),
    ]
    paired = _paired_table(summary)
    if paired is not None:
        blocks += [
            Heading(f"Paired differences to {_name(summary['study']['paired_reference'])}"),
            Para(
                "Metric of the controller minus that of the reference controller on the same "
                "runs (same plant noise), with the 95 % paired-bootstrap BCa CI; negative = "
                "lower than the reference."
            ),
            paired,
        ]
    ablation = _ablation_table(summary)
    if ablation is not None:
        blocks += [
            Heading("What each part buys: room and share realised"),
            Para(
                "Room: how much lower the metric is with a perfect uncertainty model (the "
                "truth-ceiling rows: a decoder distilled from the virtual engine's true "
                "residual law, bench only) than with nominal NMPC. Share realised: (NMPC − "
                "controller) / room; 1 = all of it, above 1 = more than the ceiling rows "
                "(possible: a more conservative plan trades IMEP tracking for variance), "
                f"below 0 = worse than NMPC. {summary['room']['runs']} paired runs, 95 % BCa "
                "CIs."
            ),
            ablation,
        ]
    blocks += [
        Heading("Per IMEP step"),
        Para("The same metrics per reference segment (point estimates, no CIs)."),
        _segment_table(summary),
        Heading("Solve times"),
        Para(
            f"Wall time of one `controller.solve` call on this machine; the paper reports "
            f"{PAPER_GEM_SOLVE_TIME_S} s per GEM-SMPC solve on its hardware; one engine cycle "
            "at 1,500 rpm lasts 80 ms. Failures: IPOPT did not report success; fallbacks: "
            "the applied input was the controller's fallback."
        ),
        _timing_table(summary),
        *_policy_blocks(summary),
    ]
    check = _plan_check_table(summary)
    if check is not None:
        blocks += [
            Heading("Is a plan what it claims? (OCP objective against Monte Carlo)"),
            Para(
                "After every solve of a sample controller its plan (the feedback policy of each "
                f"step) is evaluated with {settings.get('plan_check_draws', 0)} fresh draws per "
                "step of (ξ, w) through f̂ and the decoder, inputs clipped to the box as the "
                "plant clips them, and compared with the OCP's own estimate of its objective "
                "(normalised units, slack penalty excluded). Sample inputs outside the box: the "
                "share of the OCP's sample inputs (its nodes, before saturation) that the plant "
                "would clip. Smallest weight: the smallest expectation weight of the sample "
                "sets (< 0: an expectation that is no average)."
            ),
            check,
        ]
    blocks += [
        Heading("Figures"),
        Image(
            "ca50_trajectories.png",
            "CA50 over the cycles per controller: mean (bold), 5–95 % band across runs, set "
            "point (dashed), constraint box [2, 13] °CA (dotted); vertical lines: IMEP steps.",
        ),
        Image(
            "mean_trajectories.png",
            "Mean CA50 (top) and mean IMEP (bottom) of every controller against the reference.",
        ),
        Image("solve_times.png", "Solve-time histogram per controller."),
        Image(
            "tradeoff.png",
            "Trade-offs: CA50 variance against IMEP RMSE, and share CA50 ≥ 13 against share "
            "CA50 ≤ 2, one point per controller with its 95 % CI cross (the per-step table "
            "above shows where the differences arise).",
        ),
    ]
    blocks += _predicted_distributions(study_dir, out, settings, mdir, tables)
    if model_figs:
        blocks.append(Heading("Uncertainty model (from the models directory)"))
        blocks += [
            Image(p.relative_to(out).as_posix(), p.stem.replace("_", " ")) for p in model_figs
        ]
    md = render_markdown(blocks)
    atomic_write(out / "report.md", md.encode())
    atomic_write(out / "report.html", render_html(blocks, out, "GEM-SMPC study").encode())
    return out / "report.md"
