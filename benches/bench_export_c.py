"""Time per decision of the exported C policy (`gemsmpc export --format c`), measured in a C
loop, against the Rust policy through the binding.

The policy: `--policy DIR`, or by default one of the size `gemsmpc policy` trains with its
default settings (virtual engine: 5 features, `PolicySettings().members` members of hidden
widths `PolicySettings().hidden`, tanh, `PolicySettings().anchors` anchors; random weights,
which cost the same). States: features near the anchors (in distribution). The C loop calls
`gemsmpc_policy` on each state in turn, `--reps` passes per run, timed with
clock_gettime(CLOCK_MONOTONIC); the Rust policy is timed as `Policy.decide_into` per call
(the closed loop's path: includes the Python call overhead) and as `decide_batch` per row
(the Rust work alone). Median over `--runs` runs.

Run: PYTHONPATH=python .venv/bin/python benches/bench_export_c.py [--policy DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "policy.h"

int main(int argc, char **argv)
{
    FILE *fp = fopen(argv[1], "rb");
    int n = atoi(argv[2]), reps = atoi(argv[3]), runs = atoi(argv[4]);
    int r, p, i, j, nin = GEMSMPC_POLICY_NIN;
    double *f = malloc(sizeof(double) * (size_t)n * (size_t)nin), u[GEMSMPC_POLICY_NU];
    volatile double sink = 0.0;
    if (fp == NULL || f == NULL || fread(f, sizeof(double), (size_t)n * (size_t)nin, fp)
        != (size_t)n * (size_t)nin) return 1;
    fclose(fp);
    for (r = 0; r < runs; ++r) {
        struct timespec t0, t1;
        long inside = 0;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (p = 0; p < reps; ++p) {
            for (i = 0; i < n; ++i) {
                const double *x = f + (size_t)i * nin;
                inside += gemsmpc_policy(x, x + GEMSMPC_POLICY_NX, u);
                for (j = 0; j < GEMSMPC_POLICY_NU; ++j) sink += u[j];
            }
        }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        printf("%.3f %ld\n", ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec))
               / ((double)reps * n), inside);
    }
    return sink == 12345.678;
}
"""


def default_policy():  # type: ignore[no-untyped-def]
    from gemsmpc.experiments.dagger import PolicySettings, policy_names
    from gemsmpc.models.networks import MlpSpec
    from gemsmpc.policy.file import PolicyFile
    from gemsmpc.system import load_system

    s = PolicySettings()
    system = load_system(None)
    feats, outs = policy_names(system)
    n_in, n_u = len(feats), len(outs)
    rng = np.random.default_rng(0)
    sizes = [n_in, *s.hidden, n_u]
    members = tuple(
        MlpSpec(tuple(rng.standard_normal((o, i)) / np.sqrt(i)
                      for i, o in zip(sizes[:-1], sizes[1:], strict=True)),
                tuple(0.1 * rng.standard_normal(o) for o in sizes[1:]),
                (s.activation,) * len(s.hidden) + ("identity",))
        for _ in range(s.members))
    return PolicyFile(members, rng.uniform(1, 5, n_in), rng.uniform(0.5, 2, n_in),
                      system.u_low, system.u_high, rng.standard_normal((s.anchors, n_in)),
                      1.0, 0.05, feats, outs), system.dims.n_x


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, default=None, help="policy directory (default: "
                    "random weights of the default `gemsmpc policy` size)")
    ap.add_argument("--system", default=None, help="the policy's system (with --policy)")
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=50, help="passes over the states per run")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--cflags", default="-std=c99 -O2", help="compiler flags (default %(default)s)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    from gemsmpc.policy.export_c import write_c
    from gemsmpc.policy.file import load_policy
    from gemsmpc.system import load_system

    if args.policy is None:
        p, n_x = default_policy()
    else:
        p, n_x = load_policy(args.policy), load_system(args.system).dims.n_x
    rng = np.random.default_rng(1)
    a = p.anchors[rng.integers(0, p.anchors.shape[0], args.states)]
    f = np.ascontiguousarray(p.feat_mean + p.feat_scale * (a + 0.1 * rng.standard_normal(a.shape)))
    cc = shutil.which("cc")
    if cc is None:
        print("no C compiler (cc)", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        write_c(p, n_x, t / "policy.c")
        (t / "bench.c").write_text(DRIVER)
        f.tofile(t / "states.bin")
        subprocess.run([cc, *args.cflags.split(), "-o", str(t / "bench"), str(t / "bench.c"),
                        str(t / "policy.c"), "-lm"], check=True)
        out = subprocess.run([str(t / "bench"), str(t / "states.bin"), str(args.states),
                              str(args.reps), str(args.runs)], check=True, capture_output=True,
                             text=True).stdout.split("\n")
    c_ns = [float(line.split()[0]) for line in out if line.strip()]
    core = p.to_core()
    u, g = np.empty(p.n_u), np.empty(2)
    into_ns, batch_ns = [], []
    for _ in range(args.runs):
        t0 = time.perf_counter_ns()
        for row in f:
            core.decide_into(row, u, g)
        into_ns.append((time.perf_counter_ns() - t0) / len(f))
        t0 = time.perf_counter_ns()
        core.decide_batch(f)
        batch_ns.append((time.perf_counter_ns() - t0) / len(f))
    res = {
        "policy": str(args.policy) if args.policy else "default size, random weights",
        "members": len(p.members), "sizes": p.members[0].sizes,
        "activations": list(p.members[0].activations), "anchors": int(p.anchors.shape[0]),
        "states": args.states, "reps": args.reps, "runs": args.runs, "cflags": args.cflags,
        "c_ns_per_decision": {"median": statistics.median(c_ns), "runs": c_ns},
        "rust_decide_into_ns": {"median": statistics.median(into_ns), "runs": into_ns},
        "rust_decide_batch_ns_per_row": {"median": statistics.median(batch_ns),
                                         "runs": batch_ns},
    }
    print(f"policy: {res['policy']}: {res['members']} members {res['sizes']}, "
          f"{res['anchors']} anchors; {args.states} states x {args.reps} passes, "
          f"{args.runs} runs")
    print(f"C ({args.cflags}) gemsmpc_policy:  median {res['c_ns_per_decision']['median']:8.0f} "
          f"ns/decision")
    print(f"Rust decide_into (via Python):  median {res['rust_decide_into_ns']['median']:8.0f} "
          f"ns/decision")
    print(f"Rust decide_batch, per row:     median "
          f"{res['rust_decide_batch_ns_per_row']['median']:8.0f} ns/decision")
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
