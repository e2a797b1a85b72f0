"""`gemsmpc export`: the learned policy without Python, as one C99 file + header or as an
ONNX model (docs/policy.md, "Deploying without Python")."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from gemsmpc.commands import check_output_file

FORMATS = ("c", "onnx")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "export",
        help="export a learned policy as dependency-free C99 (FILE.c + FILE.h) or ONNX",
        description="Write the policy of --policy (a `gemsmpc policy` output) for use without "
        "Python: --format c writes FILE.c and FILE.h (int gemsmpc_policy(x, ref, u): "
        "1 inside the guard, 0 handed over, < 0 bad input), --format onnx an ONNX model "
        "(inputs x, ref; outputs u, inside, distance, disagreement; float64). The features "
        "split into x and ref by --system (the policy's system: the virtual engine by "
        "default). docs/policy.md.",
    )
    p.add_argument("--policy", type=Path, required=True, metavar="DIR",
                   help="policy directory (policy.json + policy.npz)")
    p.add_argument("--format", default="c", metavar="FORMAT",
                   help=f"one of {', '.join(FORMATS)} (default c)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="file to write (c: FILE.c, and the header next to it as FILE.h)")
    return p


def run(args: argparse.Namespace) -> int:
    from gemsmpc.commands import load_system_arg
    from gemsmpc.policy.file import load_policy, policy_sha256

    if args.format not in FORMATS:
        raise ValueError(f"--format: one of {', '.join(FORMATS)}, got {args.format!r}")
    out: Path = args.out
    check_output_file(out, "--out")
    if args.format == "c":
        header = out.with_suffix(".h")
        if header == out:
            raise ValueError(f"--out {out}: ends in .h, the header's name; give FILE.c")
        check_output_file(header, "--out (its header)")
    load_system_arg(args)
    system = args.system
    policy = load_policy(args.policy)
    d = system.dims
    n_x, n_ref = d.n_x, len(d.tracked)
    if (policy.n_in, policy.n_u) != (n_x + n_ref, d.n_u):
        raise ValueError(
            f"policy {args.policy}: maps {policy.n_in} -> {policy.n_u} values, system "
            f"{system.name!r} has x ({n_x}) + reference ({n_ref}) -> u ({d.n_u}); give the "
            f"policy's system with --system"
        )
    provenance = f"policy {policy_sha256(args.policy)} (SHA-256 of its npz), system {system.name}"
    if args.format == "c":
        from gemsmpc.policy.export_c import write_c

        c_path, h_path = write_c(policy, n_x, out, provenance)
        print(f"policy written to {c_path} and {h_path} (C99; {policy.n_in} features -> "
              f"{policy.n_u} inputs, {len(policy.members)} members)")
    else:
        from gemsmpc.policy.export_onnx import write_onnx

        path = write_onnx(policy, n_x, out, provenance)
        print(f"policy written to {path} (ONNX; inputs x ({n_x}), ref ({n_ref}); outputs u "
              f"({policy.n_u}), inside, distance, disagreement)")
    return 0
