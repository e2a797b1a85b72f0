"""Runs that another study has already computed, copied instead of solved again.

A run's closed loop depends on the study's loop settings: the system, the seed, the cycles,
the schedule and segment, the start, the models and the slack threshold. It also depends
on the controller's row, that controller's options and the run index. It does not depend
on the other controllers, the number of runs or the plan check: the check draws from its own
stream and never touches the loop (`closed_loop.simulate_run`; `test_plan_check_every`
checks it). So run r of controller c is the same run in any two studies that agree on those
settings, on the same packages and instruction set. `gemsmpc paper`'s ablation shares NMPC,
PC- and GEM-SMPC on its 20 runs with the main study, and it copies those 60 runs.

A copied run is the source file's columns with two changes. The plan check's columns hold
what the target study's own check would record: NaN if the target has no check, the source's
values if both studies check the same cycles with the same draws (the check's stream depends
on the seed, run and cycle only), and no reuse otherwise. Its timing columns are the ones
measured when the source computed it (the same solves). Its file metadata names the source
(`reused_from`: the study directory and its settings digest).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from gemsmpc.experiments.protocol import StudySettings
from gemsmpc.experiments.storage import (
    check_run_file,
    manifest_settings,
    read_manifest,
    run_path,
    write_run,
)
from gemsmpc.experiments.summary import PLAN_COLUMNS

__all__ = ["PLAN_COLUMNS", "copy_reusable_runs", "loop_key"]

# PLAN_COLUMNS (the summary's): the only columns a copy may change.

#: Settings that do not change a run's closed loop (module doc).
_NOT_LOOP = ("controllers", "runs", "plan_check_draws", "plan_check_every", "controller_config")


def loop_key(settings: StudySettings, controller: str) -> dict[str, Any]:
    """Everything that decides the closed loop of `controller`'s runs in a study with
    `settings` (module doc): its settings without the ones that do not, plus the options
    that apply to the controller (its own and the "*" entry)."""
    d = {k: v for k, v in settings.to_json().items() if k not in _NOT_LOOP}
    cfg = settings.controller_config
    d["options"] = {k: cfg[k] for k in (controller, "*") if k in cfg}
    return d


def _plan_mode(source: StudySettings, target: StudySettings) -> str | None:
    """"nan": the target checks no plan; "copy": both check the same cycles with the same
    draws; None: the check columns cannot be reused."""
    if target.plan_check_draws == 0:
        return "nan"
    same = (source.plan_check_draws, source.plan_check_every) == (
        target.plan_check_draws, target.plan_check_every)
    return "copy" if same else None


def copy_reusable_runs(
    source_dir: str | Path,
    target_dir: Path,
    target: StudySettings,
    manifest: dict[str, Any],
    pending: list[tuple[str, int]],
) -> list[tuple[str, int]]:
    """Copy the runs of `pending` ((controller, run) pairs of the target study, whose
    directory `target_dir` the caller holds, `manifest` its manifest) that the study in
    `source_dir` has finished with the same closed loop (module doc); returns the pairs
    copied. Nothing is copied from a source that is missing, unreadable, another platform's,
    or whose start state or loop settings differ."""
    try:
        src_manifest = read_manifest(Path(source_dir))
        source = manifest_settings(src_manifest, str(source_dir))
    except (OSError, ValueError):
        return []
    same_place = all(src_manifest.get(k) == manifest.get(k)
                     for k in ("x0", "u_start", "platform", "package_version",
                               "plant_version"))
    mode = _plan_mode(source, target)
    if not same_place or mode is None:
        return []
    copied = []
    for c, r in pending:
        if c not in source.controllers or r >= source.runs:
            continue
        if loop_key(source, c) != loop_key(target, c):
            continue
        path = run_path(Path(source_dir), c, r)
        try:
            check_run_file(path, source, c, r)
        except (OSError, ValueError):
            continue  # not finished there (or damaged): computed here
        table = pq.read_table(path)
        columns = {name: table.column(name).to_numpy(zero_copy_only=False)
                   for name in table.column_names}
        if mode == "nan":
            for name in PLAN_COLUMNS:
                columns[name] = [math.nan] * target.cycles
        write_run(target_dir, target, c, r, columns,
                  reused_from={"study": str(Path(source_dir).resolve()),
                               "settings_digest": source.digest()})
        copied.append((c, r))
    return copied
