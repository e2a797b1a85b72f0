"""`gemsmpc paper`: the main job, data → models → closed-loop study → report → ablation.

On the virtual engine (the default) it is the paper's job. `--system FILE` runs the same
stages on any system (`for_system`): its campaign, its models (the truth-ceiling variant
only for a plant with a true residual law), the paper's four controllers (and the oracle
when the plant has a mean) on the system's reference schedule, and the ablation's rows the
plant supports; the system file's `[paper]` table may set the sizes and the main study's
rows, and add studies on plant variants (other system files the same models serve) and
on further reference protocols (docs/systems.md, "The main job").

Each stage writes into its own folder of `--out` (`data/`, `models/`, `study/`, `report/`,
`variants/NAME/{study,report}`, `protocols/NAME/{study,report}`, `ablation/{study,report}`)
and is skipped when its outputs are complete and valid, so an
interrupted job resumes where it stopped (the study stages also resume inside, run by run).
`DIR/paper.json` holds the job's settings; another job into the same folder (e.g. `--quick`
after a full job) is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least
from gemsmpc.controllers.table import PAPER
from gemsmpc.experiments import ablation
from gemsmpc.experiments.protocol import StudySettings

#: The protocol's defaults (runs, cycles, reference segment) are the study's.
_STUDY = StudySettings(controllers=PAPER)
JOB_FILE = "paper.json"
MARKER = ".stage.json"


@dataclass(frozen=True)
class JobSettings:
    """The embedded defaults of the main job (paper: 50,000 cycles, 50 runs × 120 cycles)."""

    #: the data's budget in plant cycles (a first model's campaign included)
    data_cycles: int = 50_000
    data_seed: int = 0
    #: the data-collection design (`gemsmpc data --design`, docs/data.md): "closed-loop",
    #: measured best on the engine (docs/models.md, "what the data buys": PC-SMPC takes the
    #: whole room, against two thirds with APRBS at the same budget), logs `first_cycles`
    #: APRBS cycles (seed data_seed + 1) for a first model (`gemsmpc train`, no figures),
    #: then data_cycles − first_cycles cycles of NMPC on it; "aprbs": one APRBS campaign
    data_design: str = "closed-loop"
    first_cycles: int = 10_000
    train_options: tuple[str, ...] = ()
    # The paper's four, then the labelled ORACLE baseline (knows the engine's f; cheap): the
    # noise floor of the virtual engine, for context.
    controllers: tuple[str, ...] = (*PAPER, "oracle")
    runs: int = _STUDY.runs
    cycles: int = _STUDY.cycles
    segment: int = _STUDY.segment
    study_seed: int = 0
    bootstrap: int = 2000
    # The ablation (what each part buys, docs/method.md): NMPC, PC- and GEM-SMPC and every
    # ablation row of the controller table on the model variants they need, paired on fewer
    # runs than the main table (its CIs show it).
    variants: tuple[str, ...] = ablation.model_variants()
    ablation_controllers: tuple[str, ...] = ablation.study_controllers()
    ablation_runs: int = 20
    ablation_plan_check_draws: int = 0
    #: the main studies check a stratified third of the cycles' plans (cycle k of run r when
    #: (k + r) mod 3 = 0): the check is two thirds of a sample controller's run, and on the
    #: main job's 50 runs its statistics on a third stayed inside the bootstrap CIs of the
    #: full check's, again on the closed-loop design's models, where a quarter or a sixth did
    #: not (docs/controllers.md, "The plan check"; benches/plan_check_share.py)
    plan_check_every: int = 3
    #: `--system` of another system than the engine (its file or name), forwarded to every
    #: stage; None: the virtual engine (then absent from paper.json, as before systems)
    system: str | None = None
    #: further main studies on plant variants: (name, system file) (`[paper] variants`)
    plant_variants: tuple[tuple[str, str], ...] = ()
    #: further studies on the main system: (name, runs, cycles, segment or None, schedule)
    protocols: tuple[tuple[str, int, int, int | None, tuple[Any, ...]], ...] = ()

    def to_json(self) -> dict[str, Any]:
        d = {k: _jsonable(v) for k, v in self.__dict__.items()}
        for k in ("system", "plant_variants", "protocols"):
            if not d[k]:  # absent for the engine, as before systems
                del d[k]
        return d

    def system_argv(self) -> list[str]:
        """`--system` for the stages' commands (none for the engine)."""
        return [] if self.system is None else ["--system", self.system]


def _jsonable(v: Any) -> Any:
    return [_jsonable(x) for x in v] if isinstance(v, tuple | list) else v


FULL = JobSettings()
#: `--quick`: a small end-to-end run (about a minute): small data, short training, 2 runs of
#: 16 cycles (the schedule's rows 4 cycles each).
QUICK = JobSettings(
    data_cycles=5_000,
    first_cycles=2_000,
    train_options=("--epochs-fhat", "4", "--epochs-wae", "3", "--eval-samples", "300"),
    runs=2,
    cycles=16,
    segment=4,
    bootstrap=300,
    ablation_runs=2,
)

#: `--quick` on another system than the engine: the truth ceiling's states per epoch and in
#: its scaling draw (`gemsmpc train --truth-states`).
QUICK_TRUTH_STATES = 2_000
#: `--quick` on another system: cycles per row of each further protocol's schedule.
QUICK_SEGMENT = 4


def for_system(job: JobSettings, system: Any, plant: Any) -> JobSettings:
    """`job` for another system than the engine: its schedule (its own first cycles; the study
    at least 30 cycles past the schedule's last step, `--quick` exactly 10; `--quick` trains
    f̂ at its default epochs, the truth ceiling on `QUICK_TRUTH_STATES` and the paper's four
    controllers only), the oracle only for a
    plant with a mean, the truth-ceiling variant and rows only for a plant with a true
    residual law, the other ablation rows only where the plant has what they need. The
    system's `[paper]` table sets the full job's sizes and main rows (given ones; a row the
    plant cannot run is refused, one line) and adds its plant variants and protocols (in
    `--quick` too: the paper's four, 2 runs, each protocol row `QUICK_SEGMENT` cycles)."""
    from gemsmpc.controllers.table import TABLE
    from gemsmpc.experiments.ablation import CEILING_VARIANT, needs_plant_mean
    from gemsmpc.plant.interface import has_mean

    mean = has_mean(plant)
    law = callable(getattr(plant, "residual_law", None))
    last = max(c for c, _v in system.reference.schedule)
    tail = 10 if job is QUICK else 30

    def keep(name: str) -> bool:
        if needs_plant_mean(name) and not mean:
            return False
        e = TABLE.get(name)
        return law or e is None or e.variant != CEILING_VARIANT

    source = str(system.source) if system.source is not None else system.name
    pp = system.paper
    quick = job is QUICK
    controllers = tuple(c for c in job.controllers if keep(c))
    if pp.controllers is not None and not quick:
        _check_rows(system, plant, pp.controllers)
        controllers = pp.controllers
    if job is QUICK:
        # the paper's four only (the oracle's trim of a reference is a least-squares over the
        # plant's mean: half a minute a run on the CSTR, whose mean is a quadrature)
        controllers = tuple(c for c in controllers if c in PAPER)
    train = job.train_options
    if job is QUICK and "--epochs-fhat" in train:
        # f̂ at its default epochs: 4 leave the CSTR's f̂ at twice its noise floor and the
        # OCPs on it (PC-SMPC: IPOPT's 300 iterations on every solve) far slower than the
        # training saved (f̂'s default training: seconds on the quick campaign)
        i = train.index("--epochs-fhat")
        train = train[:i] + train[i + 2:]
    if job is QUICK and law and CEILING_VARIANT in job.variants:
        # the truth ceiling distils the true law on 100,000 + epochs x 40,000 states: minutes
        # for a law whose f costs per state (e.g. a quadrature); a short job distils fewer
        train = (*train, "--truth-states", str(QUICK_TRUTH_STATES))
    if quick:
        cycles = last + tail
    else:
        cycles = pp.cycles if pp.cycles is not None else max(job.cycles, last + tail)
    full = {} if quick else {k: v for k, v in (
        ("data_cycles", pp.data_cycles), ("runs", pp.runs),
        ("ablation_runs", pp.ablation_runs)) if v is not None}
    runs = job.runs if quick or pp.runs is None else pp.runs
    protocols = tuple(
        (pr.name, runs if quick or pr.runs is None else pr.runs,
         QUICK_SEGMENT * (len(pr.schedule) + 1) if quick else pr.cycles,
         QUICK_SEGMENT if quick else None, tuple((f, tuple(v)) for f, v in pr.schedule))
        for pr in pp.protocols)
    return dataclasses.replace(
        job,
        # one APRBS campaign: the closed-loop design is measured on the engine only (and a
        # closed loop of NMPC solves on a plant whose model is an ODE costs minutes)
        data_design="aprbs",
        train_options=train,
        controllers=controllers,
        ablation_controllers=tuple(c for c in job.ablation_controllers if keep(c)),
        variants=tuple(v for v in job.variants if law or v != CEILING_VARIANT),
        cycles=cycles,
        segment=None,
        system=source,
        plant_variants=tuple(_plant_variant(system, v) for v in pp.variants),
        protocols=protocols,
        **full,
    )


def _check_rows(system: Any, plant: Any, rows: tuple[str, ...]) -> None:
    """ValueError (one line) for a `[paper] controllers` row that is not in the controller
    table or that the plant cannot run."""
    from gemsmpc.controllers.table import TABLE
    from gemsmpc.experiments.ablation import check_plant_rows

    bad = [c for c in rows if c not in TABLE]
    if bad:
        raise ValueError(f"system {system.name!r}: [paper] controllers: {', '.join(bad)} not "
                         f"in the controller table (gemsmpc study --list)")
    check_plant_rows(system, plant, rows)


def _plant_variant(system: Any, spec: str) -> tuple[str, str]:
    """(name, file) of a `[paper] variants` entry: a file relative to the system's file, or
    a shipped system's name; ValueError (one line) unless the same models serve it
    (`System.model_key`)."""
    from gemsmpc.system import load_system

    here = None if system.source is None else Path(system.source).parent / spec
    other = load_system(here if here is not None and here.is_file() else spec)
    if other.model_key() != system.model_key():
        raise ValueError(f"system {system.name!r}: [paper] variants: {spec!r} (system "
                         f"{other.name!r}) differs in what the models depend on (states, "
                         f"inputs, noise or latent dimension, normalisation)")
    return other.name, str(other.source) if other.source is not None else other.name


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "paper",
        help="the main job: data, models, closed-loop study of the four controllers, report",
        description="Run every stage of the paper's study into OUT/{data,models,study,report}; "
        "complete stages are skipped, an interrupted job resumes.",
    )
    p.add_argument("--out", type=Path, default=Path("results"), help="job directory (results)")
    p.add_argument("--quick", action="store_true", help="small end-to-end run (for testing)")
    p.add_argument(
        "--workers",
        type=int_at_least(1),
        default=2,
        help="worker processes of the studies and of the uncertainty models' training (2: "
        "one per core of the target machine)",
    )
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


# -- stage machinery ----------------------------------------------------------------------------


def invoke(name: str, argv: list[str]) -> None:
    """Run `gemsmpc <name> <argv>` in this process; raise RuntimeError if it fails."""
    from gemsmpc.cli import build_parser
    from gemsmpc.commands import load_system_arg

    try:
        args = build_parser().parse_args([name, *argv])
    except SystemExit as exc:
        raise RuntimeError(f"gemsmpc {name} {' '.join(argv)}: bad arguments") from exc
    load_system_arg(args)
    rc = int(args._run(args) or 0)
    if rc != 0:
        raise RuntimeError(f"gemsmpc {name} {' '.join(argv)} exited with {rc}")


def _fingerprint(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def _marker_ok(folder: Path, fingerprint: str) -> bool:
    try:
        return bool(json.loads((folder / MARKER).read_text()).get("fingerprint") == fingerprint)
    except (OSError, json.JSONDecodeError):
        return False


def _write_marker(folder: Path, fingerprint: str, seconds: float) -> None:
    from gemsmpc.fileio import atomic_write_json

    atomic_write_json(folder / MARKER, {"fingerprint": fingerprint, "seconds": seconds})


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _check_job(out: Path, job: JobSettings, quick: bool) -> None:
    from gemsmpc.fileio import atomic_write_json

    path = out / JOB_FILE
    wanted = {"quick": quick, "settings": job.to_json()}
    if path.exists():
        have = json.loads(path.read_text())
        if have != wanted:
            kind = "quick" if have.get("quick") else "full"
            raise ValueError(
                f"{out} holds a paper job with other settings ({kind} job); choose another --out"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, wanted)


# -- the stages ---------------------------------------------------------------------------------


def _loads(load: Any, folder: Path) -> bool:
    try:
        load(folder)
        return True
    except Exception:
        return False


def _valid_data(folder: Path) -> bool:
    from gemsmpc.plant.dataset import load_dataset

    return _loads(load_dataset, folder)


def _valid_models(folder: Path) -> bool:
    from gemsmpc.models import load_models

    return _loads(load_models, folder)


def _command_stage(
    stage: str,
    command: str,
    folder: Path,
    argv: list[str],
    fp: str,
    *,
    valid: Any,
    noun: str,
    doing: str,
    extra: list[str],
) -> str:
    """Run `gemsmpc <command> <argv + extra>` into `folder` unless its marker says `fp` and
    `valid(folder)`; afterwards `folder` must be valid (load as `noun`). Returns `fp`."""
    if _marker_ok(folder, fp) and valid(folder):
        _say(f"[{stage}] complete, skipped ({folder})")
        return fp
    _say(f"[{stage}] {doing} -> {folder}")
    t0 = time.perf_counter()
    invoke(command, argv + extra)
    if not valid(folder):
        raise RuntimeError(f"[{stage}] finished but {folder} does not load as {noun}")
    _write_marker(folder, fp, time.perf_counter() - t0)
    _say(f"[{stage}] done in {time.perf_counter() - t0:.1f} s")
    return fp


def _stage_data(out: Path, job: JobSettings, progress: bool) -> str | None:
    """The data stage: one campaign of `job.data_design` into OUT/data; for "closed-loop"
    first the first model's APRBS campaign and training (OUT/first/{data,models})."""
    folder = out / "data"
    extra = ["--force"] + ([] if progress else ["--no-progress"])
    if job.data_design != "closed-loop":
        argv = ["--cycles", str(job.data_cycles), "--seed", str(job.data_seed), "--out",
                str(folder), *job.system_argv()]
        if job.data_design != "aprbs":  # the aprbs campaign keeps its fingerprint
            argv += ["--design", job.data_design]
        return _command_stage("data", "data", folder, argv, _fingerprint("data", argv),
                              valid=_valid_data, noun="a dataset",
                              doing=f"excitation campaign, {job.data_cycles} cycles",
                              extra=extra)
    first = out / "first"
    argv = ["--cycles", str(job.first_cycles), "--seed", str(job.data_seed + 1), "--out",
            str(first / "data"), *job.system_argv()]
    fp = _command_stage("first data", "data", first / "data", argv,
                        _fingerprint("first data", argv), valid=_valid_data, noun="a dataset",
                        doing=f"the first model's excitation campaign, {job.first_cycles} "
                              "cycles", extra=extra)
    argv = ["--data", str(first / "data"), "--out", str(first / "models"), "--no-plots",
            *job.train_options, *job.system_argv()]
    fp = _command_stage("first model", "train", first / "models", argv,
                        _fingerprint("first model", argv, fp), valid=_valid_models,
                        noun="models", doing="training the first model",
                        extra=[] if progress else ["--no-progress"])
    n = job.data_cycles - job.first_cycles
    argv = ["--design", "closed-loop", "--models", str(first / "models"), "--cycles", str(n),
            "--seed", str(job.data_seed), "--out", str(folder), *job.system_argv()]
    return _command_stage("data", "data", folder, argv, _fingerprint("data", argv, fp),
                          valid=_valid_data, noun="a dataset",
                          doing=f"closed-loop campaign on the first model, {n} cycles "
                                f"(budget {job.data_cycles} with the first campaign)",
                          extra=extra)


def _stage_models(out: Path, job: JobSettings, upstream: str | None, progress: bool,
                  workers: int) -> str | None:
    folder = out / "models"
    if upstream is None:
        _say("[models] skipped: no data")
        return None
    argv = ["--data", str(out / "data"), "--out", str(folder), *job.train_options,
            *job.system_argv()]
    if job.variants:
        argv += ["--variants", ",".join(job.variants)]
    return _command_stage(
        "models",
        "train",
        folder,
        argv,
        _fingerprint("models", argv, upstream),
        valid=_valid_models,
        noun="models",
        doing="training prediction and uncertainty models",
        # the workers do not change the models (models/parallel.py): not in the fingerprint
        extra=["--workers", str(workers), *([] if progress else ["--no-progress"])],
    )


@dataclass(frozen=True)
class _Study:
    """One closed-loop study of the job: its stage name, folder (under OUT), system file
    (None: the job's), rows, runs, cycles, schedule (None: the system's), segment and
    plan-check draws."""

    stage: str
    folder: str
    system: str | None
    controllers: tuple[str, ...]
    runs: int
    cycles: int
    schedule: tuple[Any, ...] | None
    segment: int | None
    plan_check_draws: int
    plan_check_every: int = 1


def studies(job: JobSettings) -> list[_Study]:
    """The job's studies in order: the main one (the plan check on), one per plant variant
    and per protocol (the main study's rows and runs), the ablation (its rows and runs, no
    plan check: it compares closed loops, and the check is two thirds of a sample
    controller's run); the others check the plans of `job.plan_check_every`'s cycles."""
    draws, every = _STUDY.plan_check_draws, job.plan_check_every
    out = [_Study("study", "study", job.system, job.controllers, job.runs, job.cycles, None,
                  job.segment, draws, every)]
    out += [_Study(f"variant {name}", f"variants/{name}/study", file, job.controllers,
                   job.runs, job.cycles, None, job.segment, draws, every)
            for name, file in job.plant_variants]
    out += [_Study(f"protocol {name}", f"protocols/{name}/study", job.system, job.controllers,
                   runs, cycles, tuple(rows), seg, draws, every)
            for name, runs, cycles, seg, rows in job.protocols]
    out.append(_Study("ablation", "ablation/study", job.system, job.ablation_controllers,
                      job.ablation_runs, job.cycles, None, job.segment,
                      job.ablation_plan_check_draws))
    return out


def _stage_study(
    out: Path,
    job: JobSettings,
    upstream: str | None,
    args: argparse.Namespace,
    plan: _Study,
) -> str | None:
    """One study of `studies(job)` into OUT/plan.folder; its fingerprint (None: skipped)."""
    stage = plan.stage
    folder = out / plan.folder
    if upstream is None:
        _say(f"[{stage}] skipped: no trained models")
        return None
    from gemsmpc.experiments.runner import run_study
    from gemsmpc.experiments.summary import summarize
    from gemsmpc.system import load_system

    settings = StudySettings(
        system=load_system(plan.system),
        controllers=plan.controllers,
        runs=plan.runs,
        cycles=plan.cycles,
        seed=job.study_seed,
        segment=plan.segment,
        schedule=plan.schedule,
        plan_check_draws=plan.plan_check_draws,
        plan_check_every=plan.plan_check_every,
    )
    n = len(settings.controllers) * settings.runs
    where = f"Dask {args.scheduler}" if args.scheduler else f"{args.workers} workers"
    _say(
        f"[{stage}] {len(settings.controllers)} controllers × {settings.runs} runs × "
        f"{plan.cycles} cycles ({n} runs, {where}) -> {folder}"
    )
    t0 = time.perf_counter()
    res = run_study(
        settings,
        folder,
        models_dir=out / "models",
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
        # the runs the main study has with the same closed loop are copied from it
        # (gemsmpc.experiments.reuse: the ablation's NMPC, PC- and GEM-SMPC runs)
        reuse_from=None if plan.folder == "study" else out / "study",
    )
    summary = summarize(folder, n_boot=job.bootstrap)
    copied = f", {len(res.reused)} copied from the main study" if res.reused else ""
    _say(
        f"[{stage}] {len(res.computed)} runs computed{copied}, "
        f"{res.skipped - len(res.reused)} already finished, {time.perf_counter() - t0:.1f} s"
    )
    return _fingerprint(
        plan.stage,
        summary["study"]["settings_digest"],
        {c: e["runs"] for c, e in summary["controllers"].items()},
    )


def _stage_report(out: Path, job: JobSettings, upstream: str | None, plan: _Study) -> None:
    """The report of one study of `studies(job)`, into the `report` folder beside it."""
    study = out / plan.folder
    folder = study.parent / "report" if plan.folder != "study" else out / "report"
    stage = "report" if plan.folder == "study" else f"{plan.stage} report"
    if upstream is None:
        _say(f"[{stage}] skipped: no study")
        return
    fp = _fingerprint("report", upstream, job.bootstrap)
    if (
        _marker_ok(folder, fp)
        and (folder / "report.md").exists()
        and (folder / "report.html").exists()
    ):
        _say(f"[{stage}] complete, skipped ({folder})")
        return
    from gemsmpc.report.document import build_report

    t0 = time.perf_counter()
    path = build_report(study, folder, models_dir=out / "models", n_boot=job.bootstrap)
    _write_marker(folder, fp, time.perf_counter() - t0)
    _say(f"[{stage}] {path} and {path.with_suffix('.html')}")


def run(args: argparse.Namespace) -> int:
    from gemsmpc.experiments.start import is_shipped_engine
    from gemsmpc.system import load_system

    system = load_system(getattr(args, "system", None))
    job = QUICK if args.quick else FULL
    if not is_shipped_engine(system):
        job = for_system(job, system, system.make_plant())
    out: Path = args.out
    _check_job(out, job, args.quick)
    t0 = time.perf_counter()
    progress = not args.no_progress
    fp_data = _stage_data(out, job, progress)
    fp_models = _stage_models(out, job, fp_data, progress, args.workers)
    for plan in studies(job):
        _stage_report(out, job, _stage_study(out, job, fp_models, args, plan), plan)
    _say(f"[paper] finished in {time.perf_counter() - t0:.1f} s ({out})")
    return 0
