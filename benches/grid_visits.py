"""Closed-loop visit frequencies of the fidelity grid (models.engine_fidelity.VISIT_WEIGHTS).

Reads the run files of a study (`gemsmpc study --controllers nmpc ...`), counts every cycle's
measured state (ca50_meas, imep_meas: the conditioning state of that cycle's residual) at
its nearest grid state (distance in units of fidelity.NEAREST_SCALE) and prints the shares
in the grid's order, ready to paste into engine_fidelity.py.

    python benches/grid_visits.py --study results/study_visits --controller nmpc
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from gemsmpc.models import engine_fidelity as fidelity


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", type=Path, required=True)
    ap.add_argument("--controller", default="nmpc")
    a = ap.parse_args()
    files = sorted((a.study / "runs" / a.controller).glob("run_*.parquet"))
    if not files:
        raise SystemExit(f"no run files of {a.controller!r} in {a.study}")
    states = np.concatenate([
        np.column_stack([t.column("ca50_meas").to_numpy(), t.column("imep_meas").to_numpy()])
        for t in (pq.read_table(f, columns=["ca50_meas", "imep_meas"]) for f in files)])
    counts = fidelity.nearest_grid_counts(states)
    share = counts / counts.sum()
    print(f"# {len(files)} runs, {len(states)} cycles of {a.controller}")
    print("VISIT_WEIGHTS: tuple[float, ...] = (")
    for i in range(0, len(share), 7):
        print("    " + ", ".join(f"{v:.5f}" for v in share[i:i + 7]) + ",")
    print(")")
    for p, v in zip(fidelity.grid_points(), share, strict=True):
        if v > 0.005:
            print(f"#   ({p[0]:g}, {p[1]:g}): {100 * v:.1f} %")


if __name__ == "__main__":
    main()
