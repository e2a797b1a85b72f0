"""What the data buys in the closed loop: the share of the room of paired studies, one per
data set (design or size), side by side (docs/models.md, "How much data").

Each study is a `gemsmpc study` with NMPC, the rows to compare and a ceiling row (e.g.
`--controllers nmpc,pc,gem,pc-truth,gem-truth --runs 20 --plan-check-draws 0`) on the models
of one data set; its `summary.json` holds the room and each row's share of it
(`gemsmpc.experiments.ablation`). Prints a markdown table and draws the shares with their
95 % intervals, grouped by the label's part before "/" (e.g. "aprbs/0", "aprbs/1").

    python benches/data_buys.py --study aprbs/0=DIR --study space-filling/0=DIR ... \
        --rows pc,gem --metric ca50_variance --out data_buys.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _load(spec: str) -> tuple[str, dict]:
    if "=" not in spec:
        raise SystemExit(f"--study {spec!r}: expected LABEL=DIR")
    label, folder = spec.split("=", 1)
    path = Path(folder) / "summary.json"
    if not path.is_file():
        raise SystemExit(f"--study {label}: no {path}")
    return label, json.loads(path.read_text())


def _data(folder: str) -> str:
    """The study's models' data set (OUT/models beside OUT/data, as the main job writes
    them): its cycle budget and its records at the safe input."""
    manifest = json.loads((Path(folder) / "manifest.json").read_text())
    meta = Path(manifest.get("models_dir") or ".").resolve().parent / "data" / "metadata.json"
    if not meta.is_file():
        return "?"
    m = json.loads(meta.read_text())
    n = m["n_cycles"]
    safe = (m.get("counts") or {}).get("safety_records")
    share = f", {safe / n:.0%} at u_safe" if safe is not None else ""
    return f"{m.get('budget_cycles_total', n):,}{share}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", action="append", required=True, metavar="LABEL=DIR")
    p.add_argument("--rows", default="pc,gem", help="rows whose share is shown")
    p.add_argument("--metric", default="ca50_variance", help="the room's metric")
    p.add_argument("--out", type=Path, default=None, help="PNG to draw")
    args = p.parse_args()
    rows = [r for r in args.rows.split(",") if r]
    studies = [_load(s) for s in args.study]
    print(f"| data | cycles | {args.metric}: NMPC / best ceiling / "
          + " / ".join(rows) + " | room [95 % CI] | "
          + " | ".join(f"{r} share [95 % CI]" for r in rows) + " |")
    print("|---|---|---|---|" + "---|" * len(rows))
    for (label, s), spec in zip(studies, args.study, strict=True):
        room = s["room"][args.metric]
        ctrl = s["controllers"]
        values = [ctrl[s["room"]["nominal"]][args.metric],
                  ctrl[room["best_ceiling_row"]][args.metric], *(ctrl[r][args.metric]
                                                                 for r in rows)]
        cells = []
        for r in rows:
            g = s["gain_realised"][r][args.metric]
            cells.append(f"{g['value']:+.2f} [{g['ci95'][0]:+.2f}, {g['ci95'][1]:+.2f}]")
        lo, hi = room["ci95"]
        print(f"| {label} | {_data(spec.split('=', 1)[1])} | "
              f"{' / '.join(f'{v:.3f}' for v in values)} | "
              f"{room['value']:.3f} [{lo:.3f}, {hi:.3f}] | " + " | ".join(cells) + " |")
    if args.out is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 3.4), squeeze=False)
    labels = [lab for lab, _ in studies]
    groups = list(dict.fromkeys(lab.split("/")[0] for lab in labels))
    for ax, r in zip(axes[0], rows, strict=True):
        for i, (lab, s) in enumerate(studies):
            g = s["gain_realised"][r][args.metric]
            c = f"C{groups.index(lab.split('/')[0])}"
            ax.errorbar([i], [g["value"]], yerr=[[g["value"] - g["ci95"][0]],
                                                 [g["ci95"][1] - g["value"]]],
                        fmt="o", color=c, capsize=3)
        ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_xticks(range(len(labels)), labels, rotation=35, ha="right", fontsize=8)
        ax.set_title(f"{r}: share of the {args.metric} room", fontsize=9)
        ax.set_ylabel("share realised (1 = ceiling)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=130)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
