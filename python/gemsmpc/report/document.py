"""The study report: figures, our tables with CIs beside the paper's, solve times.

`build_report(study_dir, out_dir)` writes `report.md` (images relative), `report.html`
(self-contained: images embedded as base64) and the PNG figures into `out_dir`, and copies
the uncertainty-model figures of the models directory (if any) into `out_dir/models/`.
Every table and figure is labelled from the study's system (its state labels and units,
its declared metrics, its failure count). For the shipped engine the paper's numbers
(`gemsmpc.report.engine_paper`) are quoted as "measured on the paper's engine": context, not
targets.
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
from gemsmpc.experiments.ablation import ablation_metrics
from gemsmpc.experiments.metrics import CYCLE_TIME_S, failure_count_key
from gemsmpc.experiments.start import is_shipped_engine
from gemsmpc.experiments.storage import SUMMARY, load_runs, manifest_settings, read_manifest
from gemsmpc.experiments.summary import SUMMARY_VERSION, controller_arrays, summarize
from gemsmpc.fileio import atomic_write
from gemsmpc.platform import describe
from gemsmpc.report.engine_paper import PAPER_GEM_SOLVE_TIME_S, PAPER_LABEL, PAPER_TABLE
from gemsmpc.report.study_figures import (
    display_unit,
    metric_label,
    state_label,
    state_unit,
    trajectory_state,
)
from gemsmpc.system import System, load_system


def report_metrics(system: System) -> list[str]:
    """The metrics of the report's main tables: the variance of the first tracked state,
    the declared metrics, the RMSE of every tracked state."""
    tracked = system.reference.tracked
    return [f"{tracked[0]}_variance", *(m.name for m in system.metrics),
            *(f"rmse_{t}" for t in tracked)]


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


def _metric_table(
    summary: dict[str, Any], metrics: list[str], system: System | None = None,
    paper: bool = True,
) -> Table:
    """Ours with its 95 % CI per metric, beside the paper's value with `paper`."""
    system = load_system(system)
    header = ["controller"]
    for m in metrics:
        lab = metric_label(system, m)[0]
        header += [f"{lab}: ours", "95 % CI"] + ([f"{lab}: paper"] if paper else [])
    rows = []
    for c, entry in summary["controllers"].items():
        row = [_name(c)]
        for m in metrics:
            share = metric_label(system, m)[1]
            row += [
                _fmt(entry.get(m), share),
                _fmt_ci(entry.get("ci95", {}).get(m), share),
            ]
            if paper:
                row.append(_fmt(PAPER_TABLE.get(c, {}).get(m), share))
        rows.append(row)
    return Table(header, rows)


def _paired_table(summary: dict[str, Any], system: System | None = None) -> Table | None:
    system = load_system(system)
    rows = []
    metrics = report_metrics(system)
    ref = summary["study"].get("paired_reference", "gem")
    for c, entry in summary["controllers"].items():
        d = entry.get(f"paired_difference_vs_{ref}")
        if not d:
            continue
        row = [f"{_name(c)} − {_name(ref)} ({d['runs']} paired runs)"]
        for m in metrics:
            share = metric_label(system, m)[1]
            row.append(f"{_fmt(d[m]['mean'], share)} {_fmt_ci(d[m].get('ci95'), share)}")
        rows.append(row)
    if not rows:
        return None
    return Table(["difference"] + [metric_label(system, m)[0] for m in metrics], rows)


def _ablation_table(summary: dict[str, Any], system: System | None = None) -> Table | None:
    """room and gain_realised (gemsmpc.experiments.ablation), or None without them."""
    system = load_system(system)
    room = summary.get("room")
    if not room:
        return None
    metrics = [m for m in ablation_metrics(system) if m in room]
    lab = {m: metric_label(system, m) for m in metrics}
    header = ["", *[lab[m][0] for m in metrics]]
    rows = [["room: NMPC − best truth-ceiling row"] + [
        f"{_fmt(room[m]['value'], lab[m][1])} "
        f"{_fmt_ci(room[m].get('ci95'), lab[m][1])} "
        f"({_name(room[m]['best_ceiling_row'])})" for m in metrics]]
    for c, g in summary.get("gain_realised", {}).items():
        rows.append([f"share of the room realised: {_name(c)}"] + [
            f"{_fmt(g[m]['value'], False)} {_fmt_ci(g[m].get('ci95'), False)}"
            for m in metrics])
    return Table(header, rows)


def varying_tracked(system: System, summary: dict[str, Any]) -> list[str]:
    """The tracked states whose reference changes over the study's segments (all of them
    constant: the first tracked state)."""
    tracked = list(system.reference.tracked)
    segs = [seg for e in summary["controllers"].values() for seg in e.get("per_segment", [])]
    out = [t for t in tracked if len({seg.get(f"ref_{t}") for seg in segs}) > 1]
    return out or tracked[:1]


def _segment_table(summary: dict[str, Any], system: System | None = None) -> Table:
    """Per reference segment: the references that change, then for the first tracked state
    its mean, variance, the declared metrics and its RMSE, then mean and RMSE of the other
    tracked states."""
    system = load_system(system)
    tracked = list(system.reference.tracked)
    t0, others = tracked[0], tracked[1:]
    varying = varying_tracked(system, summary)
    header = ["controller", "cycles"]
    header += [f"{state_label(system, t)} ref" + (f" [{state_unit(system, t)}]"
               if state_unit(system, t) else "") for t in varying]
    lab0 = state_label(system, t0)
    header += [f"mean {lab0}", f"{lab0} variance"]
    shares = {m.name: m.kind in ("share_ge", "share_le") for m in system.metrics}
    for m in system.metrics:
        if not shares[m.name]:
            header.append(metric_label(system, m.name)[0])
            continue
        op = "≥" if m.kind == "share_ge" else "≤"
        who = "" if m.state == t0 else f"{state_label(system, m.state)} "
        header.append(f"share {who}{op} {m.threshold:g}")
    header.append(f"RMSE {lab0}")
    for t in others:
        header += [f"mean {state_label(system, t)}", f"RMSE {state_label(system, t)}"]
    rows = []
    for c, e in summary["controllers"].items():
        for seg in e.get("per_segment", []):
            row = [_name(c), f"{seg['cycles'][0]}–{seg['cycles'][1]}"]
            row += [f"{seg[f'ref_{t}']:g}" for t in varying]
            row += [f"{seg[f'mean_{t0}']:.3f}", f"{seg[f'{t0}_variance']:.3f}"]
            row += [_fmt(seg.get(m.name), shares[m.name]) for m in system.metrics]
            row.append(f"{seg[f'rmse_{t0}']:.4f}")
            for t in others:
                row += [f"{seg[f'mean_{t}']:.4f}", f"{seg[f'rmse_{t}']:.4f}"]
            rows.append(row)
    return Table(header, rows)


def _timing_table(summary: dict[str, Any], system: System | None = None) -> Table:
    """Solve times and counts; for the shipped engine also the share within one of its
    cycles and the factor to the paper's GEM-SMPC mean."""
    system = load_system(system)
    engine = is_shipped_engine(system)
    count = failure_count_key(system)
    header = ["controller", "mean [ms]", "median [ms]", "p95 [ms]", "max [ms]"]
    if engine:
        header += [f"≤ {1e3 * CYCLE_TIME_S:.0f} ms", "paper's GEM-SMPC 1.25 s / mean"]
    header += ["iterations mean / median", "failures", "fallbacks", "slack active", count,
               "solves"]
    rows = []
    for c, e in summary["controllers"].items():
        t = e["solve_time_s"]
        it = e["iterations"]
        its = "—" if it["mean"] is None else f"{it['mean']:.1f} / {it['median']:.0f}"
        row = [
            _name(c),
            f"{1e3 * t['mean']:.2f}",
            f"{1e3 * t['median']:.2f}",
            f"{1e3 * t['p95']:.2f}",
            f"{1e3 * t['max']:.1f}",
        ]
        if engine:
            row += [
                f"{100 * t['share_within_cycle']:.1f} %",
                f"{PAPER_GEM_SOLVE_TIME_S / t['mean']:.0f}× faster" if t["mean"] > 0 else "—",
            ]
        row += [
            its,
            str(e["failures"]),
            str(e["fallbacks"]),
            f"{100 * e['slack_active_share']:.2f} %",
            str(e.get(count, "—")),
            str(e["solves"]),
        ]
        rows.append(row)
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
    st: Any,
    models_dir: str | Path | None,
    tables: dict[str, Any],
) -> list[Block]:
    """The figure of predicted distributions at one cycle of run 0 (replayed with the models;
    `gemsmpc.report.plans`), or a note why there is none. `st`: the study's StudySettings."""
    from gemsmpc.controllers.table import entry
    from gemsmpc.report.plans import replay_cycle, replay_plans
    from gemsmpc.report.study_figures import plot_predicted_distributions

    system = st.system
    head = Heading("Predicted distributions (one cycle)")
    if not any(n in tables and entry(n).needs_models for n in st.controllers):
        return []  # baselines only: nothing is planned
    if models_dir is None or not (Path(models_dir) / "models.json").is_file():
        return [head, Para("No models directory with models.json: the plans cannot be replayed.")]
    recorded = {}
    for name, t in tables.items():
        grid = controller_arrays(t, st.cycles, system)
        if 0 in grid["runs"]:
            run = t.filter(t.column("run").to_numpy() == 0).sort_by("cycle")
            recorded[name] = np.column_stack(
                [run.column(f"{s}_meas").to_numpy() for s in system.state_names]
            )
    k = replay_cycle(st)
    plans = replay_plans(st, models_dir, recorded, k)
    if not plans:
        return []
    plot_predicted_distributions(plans, k, out / "predicted_distributions.png", system)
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


def _reference_text(system: System, st: Any) -> str:
    """The reference of the study in words (e.g. "T reference 340, 345 K, each for 20
    cycles")."""
    rows = [(c, v) for c, v in st.schedule if c < st.cycles]
    firsts = [c for c, _ in rows]
    seg = firsts[1] - firsts[0] if len(firsts) > 1 else None
    # "each for N cycles" only when it is true of every row, the last one included (it
    # holds to the end of the run)
    regular = (seg is not None and firsts == [i * seg for i in range(len(firsts))]
               and st.cycles - firsts[-1] == seg)
    parts = []
    for j, t in enumerate(system.reference.tracked):
        values = [v[j] for _, v in rows]
        unit = state_unit(system, t)
        lab = f"{state_label(system, t)} reference"
        if len(set(values)) == 1:
            parts.append(f"{lab} {values[0]:g} {unit}".rstrip())
            continue
        text = f"{lab} {', '.join(f'{v:g}' for v in values)} {unit}".rstrip()
        if regular:
            text += f", each for {seg} cycles"
        else:
            text += f", from cycles {', '.join(map(str, firsts))}"
        parts.append(text)
    return "; ".join(parts)


def _start_text(system: System, start: Any) -> str:
    if start == "trim":
        return "the plant's steady state under the trim input of the first reference."
    if start == "safe":
        return "the plant's steady state under the safe input."
    shown = ", ".join(
        f"{state_label(system, n)} = {v:g} {display_unit(u)}".rstrip()
        for n, v, u in zip(system.state_names, start, system.state_units, strict=True)
    )
    return f"the state {shown}."


def build_report(
    study_dir: str | Path,
    out_dir: str | Path,
    models_dir: str | Path | None = None,
    n_boot: int = 2000,
) -> Path:
    """Write report.md, report.html and the figures into out_dir; returns report.md's path.

    `models_dir` defaults to the one recorded in the study manifest. The tables and figures
    are labelled from the study's system (recorded in its manifest).

    # Errors
    FileNotFoundError if study_dir is not a study; ValueError if it has no finished run.
    """
    from gemsmpc.report.study_figures import (
        plot_mean_trajectories,
        plot_solve_times,
        plot_state_trajectories,
        plot_tradeoff,
    )

    study_dir, out = Path(study_dir), Path(out_dir)
    manifest = read_manifest(study_dir)
    st = manifest_settings(manifest, str(study_dir / "manifest.json"))
    system = st.system
    engine = is_shipped_engine(system)
    out.mkdir(parents=True, exist_ok=True)
    settings = manifest["settings"]
    summary = _load_or_summarize(study_dir, n_boot)
    tables = load_runs(study_dir)
    arrays = {c: controller_arrays(t, st.cycles, system) for c, t in tables.items()}
    first = trajectory_state(system)
    traj_png = f"{first}_trajectories.png"
    plot_state_trajectories(arrays, out / traj_png, system)
    plot_mean_trajectories(arrays, out / "mean_trajectories.png", system)
    plot_solve_times(arrays, out / "solve_times.png", system)
    plot_tradeoff(summary, out / "tradeoff.png", system)
    mdir = models_dir if models_dir is not None else manifest.get("models_dir")
    model_figs = copy_model_figures(Path(mdir) if mdir else None, out)

    runs = {c: e["runs"] for c, e in summary["controllers"].items()}
    complete = summary["study"]["complete"]
    tracked = system.reference.tracked
    lab0 = state_label(system, first)
    blocks: list[Block] = [
        Heading("GEM-SMPC closed-loop study" + ("" if engine else f": {system.name}"), 1),
        Para(
            f"System: `{system.name}` (version {system.version}). "
            f"{st.cycles} cycles per run; {_reference_text(system, st)}. Runs per "
            f"controller: {', '.join(f'{_name(c)} {n}' for c, n in runs.items())} of "
            f"{st.runs}{'' if complete else ' (study incomplete: partial results)'}. "
            f"Study seed {st.seed}; run r's plant noise is the same for every "
            "controller (paired comparison). Start: " + _start_text(system, st.start)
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
    ci_text = ("Confidence intervals: 95 % BCa bootstrap over runs "
               f"({summary['study']['bootstrap']['resamples']} resamples, seeded).")
    if engine:
        ci_text += (
            f" Paper columns are **{PAPER_LABEL}** (its data-driven plant and hardware): "
            "context, not targets; the virtual engine is another plant, so only the ranking "
            "and orders of magnitude are comparable."
        )
    declared = [m.name for m in system.metrics]
    blocks += [
        Para(ci_text),
        Heading(f"{lab0} variance and constraint violations"
                + (" (paper: Table teble:variance)" if engine else "")),
        _metric_table(summary, [f"{first}_variance", *declared], system, paper=engine),
        Heading("Mean tracking" + (" (paper: Table teble:mean)" if engine else "")),
        Para("RMSE over cycles of the run-mean trajectory against the reference."),
        _metric_table(summary, [f"rmse_{t}" for t in tracked], system, paper=engine),
    ]
    paired = _paired_table(summary, system)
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
    ablation = _ablation_table(summary, system)
    if ablation is not None:
        blocks += [
            Heading("What each part buys: room and share realised"),
            Para(
                "Room: how much lower the metric is with a perfect uncertainty model (the "
                "truth-ceiling rows: a decoder distilled from the plant's true residual "
                "law, bench only) than with nominal NMPC. Share realised: (NMPC − "
                "controller) / room; 1 = all of it, above 1 = more than the ceiling rows "
                "(possible: a more conservative plan trades tracking for variance), "
                f"below 0 = worse than NMPC. {summary['room']['runs']} paired runs, 95 % BCa "
                "CIs."
            ),
            ablation,
        ]
    varying = varying_tracked(system, summary)
    step = state_label(system, varying[0]) if len(varying) == 1 else "reference"
    timing = ("Wall time of one `controller.solve` call on this machine")
    if engine:
        timing += (f"; the paper reports {PAPER_GEM_SOLVE_TIME_S} s per GEM-SMPC solve on "
                   "its hardware; one engine cycle at 1,500 rpm lasts 80 ms")
    timing += (". Failures: IPOPT did not report success; fallbacks: the applied input was "
               "the controller's fallback.")
    if system.failure is not None:
        key = failure_count_key(system)
        timing += (f" {key[:1].upper()}{key[1:]}: cycles with the plant's "
                   f"{system.failure.name} flag.")
    blocks += [
        Heading(f"Per {step} step"),
        Para("The same metrics per reference segment (point estimates, no CIs)."),
        _segment_table(summary, system),
        Heading("Solve times"),
        Para(timing),
        _timing_table(summary, system),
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
    spec = system.states[system.state_index(first)]
    unit0 = state_unit(system, first)
    shares = [metric_label(system, m)[0] for m in declared]
    blocks += [
        Heading("Figures"),
        Image(
            traj_png,
            f"{lab0} over the cycles per controller: mean (bold), 5–95 % band across runs, set "
            f"point (dashed), constraint box [{spec.low:g}, {spec.high:g}] {unit0} (dotted); "
            f"vertical lines: {step} steps.".replace("  ", " "),
        ),
        Image(
            "mean_trajectories.png",
            "Mean "
            + " and mean ".join(
                f"{state_label(system, t)}{pos}"
                for t, pos in zip(tracked, _positions(len(tracked)), strict=True)
            )
            + " of every controller against the reference.",
        ),
        Image("solve_times.png", "Solve-time histogram per controller."),
        Image(
            "tradeoff.png",
            _tradeoff_caption(system, shares),
        ),
    ]
    blocks += _predicted_distributions(study_dir, out, st, mdir, tables)
    if model_figs:
        blocks.append(Heading("Uncertainty model (from the models directory)"))
        blocks += [
            Image(p.relative_to(out).as_posix(), p.stem.replace("_", " ")) for p in model_figs
        ]
    md = render_markdown(blocks)
    title = "GEM-SMPC study" + ("" if engine else f": {system.name}")
    atomic_write(out / "report.md", md.encode())
    atomic_write(out / "report.html", render_html(blocks, out, title).encode())
    return out / "report.md"


def _positions(n: int) -> list[str]:
    """Where each tracked state's panel is in the figure of mean trajectories."""
    if n == 1:
        return [""]
    if n == 2:
        return [" (top)", " (bottom)"]
    return [f" (row {i + 1})" for i in range(n)]


def _tradeoff_caption(system: System, shares: list[str]) -> str:
    from gemsmpc.report.study_figures import tradeoff_pairs

    parts = [f"{metric_label(system, y)[0].split(' [')[0]} against "
             f"{metric_label(system, x)[0].split(' [')[0]}" for x, y in tradeoff_pairs(system)]
    return ("Trade-offs: " + ", and ".join(parts) + ", one point per controller with its "
            "95 % CI cross (the per-step table above shows where the differences arise).")
