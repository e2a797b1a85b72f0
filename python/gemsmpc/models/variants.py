"""Model variants: other uncertainty models on the *same* f̂, for paired ablations.

A models directory (`gemsmpc train --out DIR`) holds f̂, the default uncertainty model and
the Gaussian model. `gemsmpc train --variants truth,wae-paper` also writes, for each listed
type, a complete models directory `DIR/variants/<type>/` with the same normalisation, f̂ and
Gaussian model and that type's uncertainty model, trained on the same residuals with the
random stream `gemsmpc train --uncertainty <type>` would use. A controller of the
controller table that names a variant (e.g. `gem-truth`: the truth ceiling) is built on
`DIR/variants/<type>`, so the rows of an ablation differ in one ingredient only.

`save_models` writes `Models.variants` there; `load_models(DIR)` loads the variants it
finds into `Models.variants` (checked like any model directory, and checked to share f̂
with the base); `Models.variant(kind)` returns one, or raises a ValueError saying how to
train it. The directory hash of a study (`models_hash`) covers the variants, so a study's
settings pin them too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from gemsmpc.models.bundle import Models
from gemsmpc.models.io import VARIANTS_DIR, load_models
from gemsmpc.models.uncertainty import get_type, kinds


def parse_variants(text: str, main_kind: str) -> tuple[str, ...]:
    """`"truth,wae-paper"` → ("truth", "wae-paper"): registered types, no repeats, not the
    main type (ValueError naming the problem)."""
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    if not names:
        raise ValueError("--variants: give at least one uncertainty type, e.g. truth,wae-paper")
    for n in names:
        if n not in kinds():
            raise ValueError(f"--variants: unknown uncertainty type {n!r} (known: "
                             f"{', '.join(kinds())})")
        if n == main_kind:
            raise ValueError(f"--variants: {n!r} is the main uncertainty model already")
    if len(set(names)) != len(names):
        raise ValueError(f"--variants: a type is listed twice in {text!r}")
    return names


def train_variants(ds: Any, base: Models, variant_kinds: Sequence[str] | Mapping[str, Any],
                   seed: int, progress: bool = False, engine: Any = None) -> dict[str, Models]:
    """Each type of `variant_kinds` trained on the residuals of `base`'s f̂ with seed `seed`
    (a sequence of types: their default configurations; a mapping: {type: config or None});
    returns {type: Models} sharing everything else with `base`."""
    from gemsmpc.models.training import train_uncertainty

    configs = (dict(variant_kinds) if isinstance(variant_kinds, Mapping)
               else dict.fromkeys(variant_kinds))
    out: dict[str, Models] = {}
    for kind, given in configs.items():
        cfg = get_type(kind).default_config() if given is None else given
        unc, history = train_uncertainty(ds, base.prediction, kind, cfg, seed, progress, engine)
        info = {k: v for k, v in base.info.items() if k not in ("metrics", "training")}
        info["variant_of"] = {"uncertainty": base.uncertainty.kind, "seed": seed}
        info["training"] = {"uncertainty_history": history}
        out[kind] = replace(base, uncertainty=unc, info=info, variants={})
    return out


def load_variants(models_dir: Path, base: Models) -> dict[str, Models]:
    """The variants under `models_dir/variants/` (none: {}), each loaded with `load_models`
    and checked to share f̂ and the normalisation with `base` (`ModelFileError` otherwise)."""
    from gemsmpc.errors import ModelFileError

    root = models_dir / VARIANTS_DIR
    if not root.exists():
        return {}
    if not root.is_dir():
        raise ModelFileError(f"{root} is not a directory (it is where the variants live)")
    out: dict[str, Models] = {}
    for sub in sorted(p for p in root.iterdir() if not p.name.startswith(".")):
        m = load_models(sub, variants=False)
        if m.uncertainty.kind != sub.name:
            raise ModelFileError(f"variant folder {sub}: holds uncertainty type "
                                 f"{m.uncertainty.kind!r}, the folder says {sub.name!r}")
        mine = (*m.prediction.net.weights, *m.prediction.net.biases)
        theirs = (*base.prediction.net.weights, *base.prediction.net.biases)
        same = len(mine) == len(theirs) and all(
            np.array_equal(a, b) for a, b in zip(mine, theirs, strict=True))
        if not same or m.normalisation.to_dict() != base.normalisation.to_dict():
            raise ModelFileError(f"variant {sub}: its f̂ or normalisation differs from the "
                                 f"models in {models_dir} (variants must share f̂)")
        out[sub.name] = m
    return out
