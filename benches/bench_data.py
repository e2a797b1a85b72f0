"""Benchmark of `gemsmpc data`: wall time of the full command for 50,000 cycles.

Plain script, prints one JSON object on stdout:

    .venv/bin/python benches/bench_data.py [--cycles 50000] [--seed 0] [--repeat 1] [--out DIR]

Each repeat runs the command as a fresh process (`python -m gemsmpc.cli data ... --force
--no-progress`, plots included unless --no-plots), so the time includes interpreter start
and imports; the phase times come from the dataset's metadata.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=50_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="dataset directory (default: temp)")
    ap.add_argument("--no-plots", action="store_true")
    args = ap.parse_args()

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_data_")
        out = Path(tmp.name) / "data"
    else:
        out = args.out
    cmd = [
        sys.executable, "-m", "gemsmpc.cli", "data",
        "--cycles", str(args.cycles), "--seed", str(args.seed), "--out", str(out),
        "--force", "--no-progress",
    ]  # fmt: skip
    if args.no_plots:
        cmd.append("--no-plots")

    walls = []
    phases = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        walls.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        meta = json.loads((out / "metadata.json").read_text())
        phases.append(meta["generation"]["timing"])

    result = {
        "benchmark": "gemsmpc data",
        "cycles": args.cycles,
        "seed": args.seed,
        "repeat": args.repeat,
        "plots": not args.no_plots,
        "wall_s": [round(w, 3) for w in walls],
        "wall_s_median": round(statistics.median(walls), 3),
        "phases_s": phases[-1],
        "campaign_cycles_per_s": round(args.cycles / phases[-1]["campaign_s"]),
        "counts": meta["counts"],
        "split": {k: meta["split"][k] for k in ("n_train", "n_test")},
        "operating_point_counts": meta["operating_point_counts"],
        "engine_version": meta["engine_version"],
        "gemsmpc_version": meta["gemsmpc_version"],
        "file_bytes": meta["file_bytes"],
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
