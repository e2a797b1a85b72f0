"""`gemsmpc policy`: learn an approximate GEM-SMPC policy by DAgger (resumable, parallel)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from gemsmpc.commands import int_at_least


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from gemsmpc.experiments.dagger import PolicySettings

    d = PolicySettings()
    p: argparse.ArgumentParser = subparsers.add_parser(
        "policy",
        help="learn an approximate GEM-SMPC policy (DAgger imitation of the exact controller)",
        description="DAgger: roll out the current policy on the plant of the models' system "
        "(--system: the virtual engine by default; the models must have been trained for it; "
        "protocol and randomised references), label every visited state with exact "
        "GEM-SMPC's input, "
        "refit, repeat. Writes policy.json + policy.npz and training.json into --out; rerun "
        "the same command to resume (finished rollouts are kept). docs/policy.md.",
    )
    p.add_argument("--models", type=Path, required=True, help="trained models directory")
    p.add_argument("--controller", choices=("gem",), default="gem",
                   help="the exact controller to imitate (gem)")
    p.add_argument("--out", type=Path, required=True, help="policy directory")
    p.add_argument("--rounds", type=int_at_least(1), default=d.rounds,
                   help=f"DAgger rounds, round 0 = exact rollouts ({d.rounds})")
    p.add_argument("--rollouts", type=int_at_least(1), default=d.rollouts,
                   help=f"rollouts per round ({d.rollouts})")
    p.add_argument("--cycles", type=int_at_least(1), default=d.cycles,
                   help=f"cycles per rollout ({d.cycles})")
    p.add_argument("--members", type=int_at_least(1), default=d.members,
                   help=f"ensemble members ({d.members})")
    p.add_argument("--steps", type=int_at_least(1), default=d.steps,
                   help=f"full-batch Adam steps per member and round ({d.steps})")
    p.add_argument("--seed", type=int_at_least(0), default=d.seed, help="seed (0)")
    p.add_argument("--workers", type=int_at_least(1), default=os.cpu_count() or 1,
                   help="local worker processes (default: CPU count); 1 runs in this process")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the rollouts on a Dask cluster (e.g. tcp://host:8786)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def run(args: argparse.Namespace) -> int:
    from gemsmpc.experiments.dagger import PolicySettings, train_policy

    settings = PolicySettings(rounds=args.rounds, rollouts=args.rollouts, cycles=args.cycles,
                              members=args.members, steps=args.steps, seed=args.seed)
    res = train_policy(args.models, args.out, settings, workers=args.workers,
                       scheduler=args.scheduler, progress=not args.no_progress,
                       system=getattr(args, "system", None))
    r = res.report
    t = r["exact_solve_time_s"]
    g = res.policy
    med = t["median_warm"]
    print(
        f"policy written to {res.out_dir}: {r['labelled_states']} labelled states from "
        f"{r['exact_solves']} exact solves ({r['exact_solves_failed']} failed, "
        f"{t['total']:.1f} s of solves, warm median "
        f"{'n/a' if med is None else f'{1e3 * med:.1f} ms'}); rollouts computed "
        f"{res.computed}, already finished {res.skipped}; guard: max distance "
        f"{g.max_distance:.3g}, max disagreement {g.max_disagreement:.3g}; wall time "
        f"{r['wall_time_s']:.0f} s"
    )
    return 0
