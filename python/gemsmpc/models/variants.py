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
from typing import Any

from gemsmpc.models.bundle import Models

# The files of the variants live in gemsmpc.models.io (save_models writes them, load_models
# reads them with load_variants); this module imports io, never the reverse.
from gemsmpc.models.io import VARIANTS_DIR, load_variants
from gemsmpc.models.training import check_latent_dim, truth_law_for
from gemsmpc.models.uncertainty import get_type, kinds

__all__ = ["VARIANTS_DIR", "load_variants", "parse_variants", "resolve_variants",
           "train_variants", "variant_models"]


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


def resolve_variants(system: Any, variant_kinds: Sequence[str] | Mapping[str, Any],
                     law: Any = None) -> dict[str, Any]:
    """{type: configuration} of `variant_kinds` (a sequence of types: their default
    configurations with the system's latent dimension; a mapping: {type: config or None}),
    every configuration (and the truth ceiling's true residual law) checked (ValueError, one
    line) before any training."""
    configs = (dict(variant_kinds) if isinstance(variant_kinds, Mapping)
               else dict.fromkeys(variant_kinds))
    resolved: dict[str, Any] = {}
    for kind, given in configs.items():
        t = get_type(kind)
        cfg = (replace(t.default_config(), latent_dim=system.dims.n_w)  # type: ignore[union-attr]
               if given is None else given)
        t.check_config(cfg)
        check_latent_dim(kind, cfg, system)  # type: ignore[arg-type]
        truth_law_for(kind, system, law)  # type: ignore[arg-type]
        resolved[kind] = cfg
    return resolved


def variant_models(base: Models, trained: Mapping[str, tuple[Any, Any]], seed: int
                   ) -> dict[str, Models]:
    """{type: Models}: `base` with each uncertainty model of `trained` ({type: (model,
    history)}, trained on base's f̂ with seed `seed`) in place of its own."""
    out: dict[str, Models] = {}
    for kind, (unc, history) in trained.items():
        info = {k: v for k, v in base.info.items() if k not in ("metrics", "training")}
        info["variant_of"] = {"uncertainty": base.uncertainty.kind, "seed": seed}
        info["training"] = {"uncertainty_history": history}
        out[kind] = replace(base, uncertainty=unc, info=info, variants={})
    return out


def train_variants(ds: Any, base: Models, variant_kinds: Sequence[str] | Mapping[str, Any],
                   seed: int, progress: bool = False, engine: Any = None,
                   workers: int = 1) -> dict[str, Models]:
    """Each type of `variant_kinds` trained on the residuals of `base`'s f̂ with seed `seed`
    (`resolve_variants`; on up to `workers` processes, `gemsmpc.models.parallel`); returns
    {type: Models} sharing everything else (the system too) with `base`.
    `train_models(..., variants=...)` trains them beside the main model instead."""
    from gemsmpc.models.parallel import train_uncertainties

    resolved = resolve_variants(base.system, variant_kinds, engine)
    done = train_uncertainties(ds, base.prediction, resolved, seed, base.system, engine,
                               progress, workers)
    return variant_models(base, {k: (m, h) for k, (m, h, _) in done.items()}, seed)
