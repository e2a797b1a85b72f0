"""Markdown tables of `gemsmpc paper --system cstr --out DIR` (every study summary.json, with
paired differences to NMPC and to do-mpc multi-stage on the ODE model); docs/cstr.md "Results".

    PYTHONPATH=python python benches/cstr_tables.py results-cstr
"""

import json
import sys
from pathlib import Path

from gemsmpc.experiments.summary import summarize

METRICS = ["rmse_cb", "cb_variance", "violation_tr", "mean_excess_tr_140",
           "max_excess_tr_140", "input_effort"]
STUDIES = ["study", "variants/cstr-constant/study", "protocols/steps/study", "ablation/study"]


def fmt(v, ci=None, p=3):
    if v is None:
        return "–"
    s = f"{v:.{p}g}"
    if ci and ci[0] is not None:
        s += f" [{ci[0]:.{p}g}, {ci[1]:.{p}g}]"
    return s


def row(cells):
    return "| " + " | ".join(cells) + " |"


def table(out, folder, refs=("nmpc", "dompc-ms-ode")):
    s = json.loads((folder / "summary.json").read_text())
    st = s["study"]["settings"]
    print(f"\n### {folder.relative_to(out)}: system {st.get('system')}, {st['runs']} runs x "
          f"{st['cycles']} cycles, schedule {st.get('schedule')}\n")
    print(row(["controller", *METRICS, "solve median / p95 [ms]", "failures"]))
    print("|---" * (len(METRICS) + 3) + "|")
    for c, e in s["controllers"].items():
        t = e.get("solve_time_s") or {}
        nan = float("nan")
        times = f"{1e3 * t.get('median', nan):.0f} / {1e3 * t.get('p95', nan):.0f}"
        print(row([c, *(fmt(e.get(m), e["ci95"].get(m)) for m in METRICS), times,
                   str(e.get("failures"))]))
    for ref in refs:
        if ref not in s["controllers"]:
            continue
        d = summarize(folder, n_boot=2000, write=False, reference=ref)
        print(f"\nPaired differences (controller − {ref}), mean [95 % BCa]:\n")
        print(row(["controller", *METRICS]))
        print("|---" * (len(METRICS) + 1) + "|")
        for c, e in d["controllers"].items():
            pd = e.get(f"paired_difference_vs_{ref}")
            if pd:
                print(row([c, *(fmt(pd[m]["mean"], pd[m]["ci95"]) if m in pd else "–"
                               for m in METRICS)]))
    if "room" in s:
        print("\nRoom (NMPC − best ceiling) and share realised:\n")
        print(json.dumps({"room": s["room"], "gain_realised": s["gain_realised"]}, indent=1))


def main() -> None:
    out = Path(sys.argv[1])
    for f in STUDIES:
        if (out / f / "summary.json").exists():
            table(out, out / f)


if __name__ == "__main__":
    main()
