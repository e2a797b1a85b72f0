"""The controller table: every controller the package knows, in one place.

One entry per controller: its study name, the label of tables and figures, its colour, whether
it needs the trained models, whether it is one of the paper's four, and its constructor.
Adding a controller is one entry here (and its module). Everything else (the study's list of
known names, the CLI's choices and help, the report's labels and colours, the benchmark's
default set) reads this table.

Controller options (`--controller-config`, `StudySettings.controller_config`) are a dict
`{name or "*": {option: value}}`. For the model controllers the options are
`ControllerConfig` options over the system's defaults (`ControllerConfig.for_system`; flat
names or groups, nested ones as dicts, e.g. `{"ipopt": {"max_iter": 100}}`) and
`"*"` applies to all of them; a baseline takes its own keyword arguments (`oracle`:
`weight_u`; `openloop`: none; the do-mpc ODE rows: `n_horizon`, `n_robust`, `ipopt`).
`check_config` refuses, naming the key, a key that names no controller (of the study), and
every option the controller would refuse.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gemsmpc.checks import positive_number
from gemsmpc.controllers.base import Controller, system_of
from gemsmpc.controllers.baselines import OpenLoopController, OracleController
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.dompc_ode import build as build_dompc_ode
from gemsmpc.controllers.dompc_ode import check_options as check_dompc_ode_options
from gemsmpc.controllers.mean import NMPC, GaussianSMPC
from gemsmpc.controllers.multistage import MultistageController
from gemsmpc.controllers.multistage import build as build_multistage
from gemsmpc.controllers.multistage import check_options as check_multistage_options
from gemsmpc.controllers.sample import GEMSMPC, PCSMPC
from gemsmpc.plant.interface import Plant
from gemsmpc.system import System, load_system

#: build(system, plant, models or None, options) -> controller
Builder = Callable[[System, Plant, Any, dict[str, Any]], Controller]
#: check(options, system): ValueError naming the first bad option (nothing built)
Checker = Callable[[dict[str, Any], System], None]


def _check_ocp_options(options: dict[str, Any], system: System) -> None:
    ControllerConfig.for_system(system).with_(**options)


def _check_oracle_options(options: dict[str, Any], system: System) -> None:
    bad = sorted(set(options) - {"weight_u"})
    if bad:
        raise ValueError(f"unknown option(s) {', '.join(bad)} (known: weight_u)")
    if "weight_u" in options:
        positive_number(options["weight_u"], "weight_u", allow_zero=True)


def _policy() -> Any:
    from gemsmpc.controllers import policy

    return policy


def _check_no_options(options: dict[str, Any], system: System) -> None:
    if options:
        raise ValueError(f"takes no options, got {', '.join(sorted(options))}")


@dataclass(frozen=True)
class ControllerEntry:
    """One row of the controller table (see the module doc)."""

    name: str
    label: str
    colour: str
    build: Builder
    needs_models: bool = True
    paper: bool = False
    help: str = ""
    #: the `OcpController` subclass of a model controller (None for a baseline)
    ocp_class: type | None = None
    #: validates the options without building anything
    check: Checker = _check_no_options
    #: the uncertainty-model type of the study's models this controller runs on: a variant
    #: on the same f̂ (`gemsmpc.models.variants`, `gemsmpc train --variants`); None = the
    #: models' own uncertainty model
    variant: str | None = None
    #: a model controller that is no `OcpController` but is built by `make_controller` and
    #: timed by `gemsmpc bench` on its own backend (the do-mpc multistage controller)
    bench_class: type | None = None
    #: the options that define an ablation row (e.g. the paper's estimator): applied over the
    #: user's options; a user option that contradicts one of them is refused
    fixed: Mapping[str, Any] = field(default_factory=dict)
    #: a labelled row built on the plant's ODE model (`Plant.ode()`, `gemsmpc.plant.ode`):
    #: refused with one line for a plant without it (`ablation.check_plant_rows`)
    needs_ode: bool = False

    @property
    def ablation(self) -> bool:
        """An ablation row: an OCP controller on a model variant or with defining options."""
        return self.variant is not None or bool(self.fixed)


def _dompc_ode_entry(name: str, label: str, colour: str, robust: bool,
                     what: str) -> ControllerEntry:
    """A do-mpc peer on the plant's ODE model (`controllers/dompc_ode.py`): robust
    (multi-stage over the example's scenarios) or nominal; no models needed."""
    return ControllerEntry(
        name, label, colour,
        lambda system, plant, _m, opts: build_dompc_ode(system, plant, opts, robust=robust),
        needs_models=False, needs_ode=True,
        help=f"labelled peer: do-mpc's {what} objective and settings (plants with ode(); "
             "optional extra 'multistage')",
        check=lambda opts, system: check_dompc_ode_options(opts, robust))


def _ocp_entry(name: str, label: str, colour: str, cls: type, help: str,
               variant: str | None = None, **fixed: Any) -> ControllerEntry:
    """The row of an OCP controller class: its options are `ControllerConfig` fields; with
    `variant`, it runs on that uncertainty-model variant of the models, with `fixed`, on
    those options (an ablation row either way). `build` gets the options of `options_for`,
    which already include `fixed`."""

    def build(system: System, plant: Plant, models: Any, options: dict[str, Any]) -> Controller:
        m = models.variant(variant) if variant else models
        config = ControllerConfig.for_system(system_of(m)).with_(**options) if options else None
        return cls(m, config)  # type: ignore[no-any-return]

    ablation = variant is not None or bool(fixed)
    return ControllerEntry(
        name, label, colour, build, paper=not ablation, help=help, ocp_class=cls,
        check=_check_ocp_options, variant=variant, fixed=dict(fixed),
    )


#: The paper's formulation of the sample OCPs (docs/method.md): its estimator (random draws,
#: ridge regression, the singleton MMD pair term), unsaturated sample inputs, no jitter.
PAPER_FORMULATION: dict[str, Any] = {
    "pce_estimator": "paper", "input_saturation": 0.0, "covariance_jitter": 0.0,
}


TABLE: dict[str, ControllerEntry] = {
    e.name: e
    for e in (
        _ocp_entry("nmpc", "NMPC", "#d62728", NMPC, "nominal NMPC on f̂"),
        _ocp_entry("gaussian", "Gaussian SMPC", "#ff7f0e", GaussianSMPC,
                   "linear-Gaussian residual, mean/covariance propagation"),
        _ocp_entry("pc", "PC-SMPC", "#2ca02c", PCSMPC,
                   "PCE sample propagation, expected quadratic cost"),
        _ocp_entry("gem", "GEM-SMPC", "#1f77b4", GEMSMPC,
                   "PCE sample propagation, MMD objective"),
        # ablation rows (issue 13): the same OCPs on the truth ceiling, a decoder distilled
        # from the plant's true residual law (simulated plants only)
        _ocp_entry("pc-truth", "PC-SMPC, truth ceiling", "#98df8a", PCSMPC,
                   "PC-SMPC on the truth-ceiling decoder (simulated plants only)",
                   variant="truth"),
        _ocp_entry("gem-truth", "GEM-SMPC, truth ceiling", "#aec7e8", GEMSMPC,
                   "GEM-SMPC on the truth-ceiling decoder (simulated plants only)",
                   variant="truth"),
        # the labelled extension: the sound OCP with the energy (distance) kernel in the MMD
        # (named for the kernel: `energy` is also an uncertainty-model type)
        _ocp_entry("gem-energy-kernel", "GEM-SMPC, energy kernel", "#9edae5", GEMSMPC,
                   "GEM-SMPC with the energy-distance MMD kernel (labelled extension)",
                   mmd_kernel="energy"),
        _ocp_entry("gem-energy-kernel-truth", "GEM-SMPC, energy kernel, truth ceiling", "#c5b0d5",
                   GEMSMPC, "GEM-SMPC with the energy-distance kernel on the truth-ceiling "
                   "decoder (simulated plants only)", variant="truth", mmd_kernel="energy"),
        # the paper as written: its estimator and formulation on the literal WAE
        _ocp_entry("pc-paper", "PC-SMPC, paper's formulation", "#bcbd22", PCSMPC,
                   "PC-SMPC with the paper's estimator on the literal-paper WAE",
                   variant="wae-paper", **PAPER_FORMULATION),
        _ocp_entry("gem-paper", "GEM-SMPC, paper's formulation", "#dbdb8d", GEMSMPC,
                   "GEM-SMPC with the paper's estimator on the literal-paper WAE",
                   variant="wae-paper", **PAPER_FORMULATION),
        ControllerEntry("multistage", "do-mpc multi-stage NMPC", "#8c564b",
                        lambda system, plant, models, opts: build_multistage(models, opts),
                        help="external reference: do-mpc's robust multi-stage NMPC (scenario "
                             "tree of the learned residual; optional extra 'multistage')",
                        check=check_multistage_options, bench_class=MultistageController),
        # the do-mpc peers on their home ground (issue 22): do-mpc's NMPC on the plant's
        # published ODE model and example setup (controllers/dompc_ode.py); they know the true
        # model structure and the example's parameter scenarios, no models needed
        _dompc_ode_entry("dompc-ms-ode", "do-mpc multi-stage NMPC, ODE model", "#c49c94",
                         True, "multi-stage NMPC on the plant's published ODE model with the "
                         "example's parameter scenarios,"),
        _dompc_ode_entry("dompc-nominal-ode", "do-mpc nominal NMPC, ODE model", "#e377c2",
                         False, "nominal NMPC on the plant's published ODE model (parameters "
                         "nominal), the example's"),
        ControllerEntry("gem-policy", "GEM-SMPC policy (learned)", "#17becf",
                        lambda system, plant, models, opts: _policy().build(models, opts),
                        help="learned approximation of GEM-SMPC (gemsmpc policy; "
                        "study --policy DIR), guard hands over to exact GEM-SMPC",
                        check=lambda opts, system: _policy().check_options(opts, system)),
        ControllerEntry("oracle", "ORACLE (knows f)", "#7f7f7f",
                        lambda system, plant, _m, opts: OracleController(system, plant, **opts),
                        needs_models=False,
                        help="labelled baseline: inverts the plant's true mean f",
                        check=_check_oracle_options),
        ControllerEntry("openloop", "OPEN LOOP (true trim)", "#9467bd",
                        lambda system, plant, _m, _opts: OpenLoopController(system, plant),
                        needs_models=False,
                        help="labelled baseline: the true trim input, no feedback"),
    )
}

#: Every controller name, in table order.
NAMES: tuple[str, ...] = tuple(TABLE)
#: The paper's four controllers (the study's default set).
PAPER: tuple[str, ...] = tuple(n for n, e in TABLE.items() if e.paper)
#: The controllers that need the trained models.
MODEL: tuple[str, ...] = tuple(n for n, e in TABLE.items() if e.needs_models)
#: The OCP controllers on the models' own uncertainty model with their defaults (the four
#: on the Rust/CasADi NLPs; one per OCP).
OCP: tuple[str, ...] = tuple(
    n for n, e in TABLE.items() if e.ocp_class is not None and not e.ablation
)
#: The ablation rows: an OCP controller on an uncertainty-model variant of the models or
#: with defining options (`ControllerEntry.fixed`).
ABLATION: tuple[str, ...] = tuple(n for n, e in TABLE.items() if e.ablation)
#: The controllers `make_controller` builds and `gemsmpc bench` times (OCP + do-mpc).
BENCH: tuple[str, ...] = (
    *OCP, *(n for n, e in TABLE.items() if e.bench_class is not None)
)


#: Deprecated names of rows (kept for one release): old name -> the row's name.
ALIASES: dict[str, str] = {
    "gem-energy": "gem-energy-kernel",
    "gem-energy-truth": "gem-energy-kernel-truth",
}


def entry(name: str) -> ControllerEntry:
    """The table row of `name` (a deprecated alias of `ALIASES`: its row, with a
    FutureWarning); ValueError naming the known controllers otherwise."""
    if name in ALIASES:
        import warnings

        warnings.warn(f"controller {name!r} is deprecated, use {ALIASES[name]!r} (the energy "
                      "kernel, not the energy uncertainty model)", FutureWarning,
                      stacklevel=2)
        name = ALIASES[name]
    try:
        return TABLE[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r} (known: {', '.join(NAMES)})") from None


def label(name: str) -> str:
    """Display label of `name` (the name itself for a name not in the table)."""
    e = TABLE.get(name)
    return e.label if e is not None else name


def colour(name: str) -> str | None:
    """Figure colour of `name` (None: matplotlib's cycle)."""
    e = TABLE.get(name)
    return e.colour if e is not None else None


def options_for(name: str, config: Mapping[str, Any]) -> dict[str, Any]:
    """The options of controller `name` from a `{name or "*": {...}}` dict, with the row's
    defining options (`ControllerEntry.fixed`) over them.

    # Errors
    ValueError when `config[name]` sets a defining option of the row to another value ("*"
    may: the row's own value wins, as the row is defined by it)."""
    e = entry(name)
    own = dict(config.get(name, {}))
    for k, v in e.fixed.items():
        if k in own and own[k] != v:
            raise ValueError(f"controller {name!r} is defined by {k} = {v!r}; it cannot be "
                             f"set to {own[k]!r} (use the row without the suffix)")
    if e.needs_models:
        return {**config.get("*", {}), **own, **e.fixed}
    return own


def check_config(
    config: Mapping[str, Any],
    controllers: Sequence[str] | None = None,
    system: System | str | None = None,
) -> None:
    """ValueError, naming the key, unless `config` is a valid `{name or "*": {options}}`.

    Every key must be "*" or a controller name, and every value an object. With the study's
    `controllers` given, every key must also apply to one of them (a name in the list; "*"
    only with a model controller in it), so that no option is silently ignored; and the
    options each of them gets (`options_for`) must be valid for it (`ControllerEntry.check`,
    which builds nothing), over the defaults of `system` (default: the virtual engine).
    """
    sysm = load_system(system)
    if not isinstance(config, Mapping):
        raise ValueError(f"controller config: expected an object {{controller: {{...}}}}, got "
                         f"{type(config).__name__}")
    for key, value in config.items():
        if key != "*" and key not in TABLE:
            raise ValueError(
                f"controller config: key {key!r} names no controller "
                f"(use \"*\" or one of {', '.join(NAMES)})"
            )
        if not isinstance(value, dict):
            raise ValueError(f"controller config: {key!r} must map to an object of options")
    if controllers is None:
        names = [k for k in config if k != "*"]
    else:
        names = list(controllers)
        for key in config:
            if key == "*":
                if not any(TABLE[n].needs_models for n in names if n in TABLE):
                    raise ValueError(
                        "controller config: key \"*\" applies to the model controllers "
                        f"({', '.join(MODEL)}), and none is in this study ({', '.join(names)})"
                    )
            elif key not in names:
                raise ValueError(
                    f"controller config: key {key!r} names no controller of this study "
                    f"({', '.join(names)}); remove it or add the controller"
                )
    for name in names:
        try:
            entry(name).check(options_for(name, config), sysm)
        except ValueError as exc:
            raise ValueError(f"controller config of {name!r}: {exc}") from None


def build_controller(
    name: str,
    plant: Plant,
    models: Any,
    config: Mapping[str, Any] | None = None,
    *,
    system: System | str | None = None,
) -> Controller:
    """Controller `name` on `plant` with `models` (a `gemsmpc.models.Models`, a models
    directory, or None for a baseline) and the options of `config` for it. `system`: the
    controlled system (default: the models' system, else the virtual engine).

    # Errors
    ValueError for an unknown name, a model controller without models, bad options.
    """
    e = entry(name)
    if e.needs_models:
        if models is None:
            raise ValueError(f"controller {name!r} needs the trained models (--models)")
        if isinstance(models, str | Path):
            from gemsmpc.models import load_models

            models = load_models(Path(models))
    if system is None:
        sysm = system_of(models) if models is not None else load_system(None)
    else:
        sysm = load_system(system)
        if e.needs_models and system_of(models).digest() != sysm.digest():
            # models of a system that agrees on what they depend on serve it (Models.for_system)
            try:
                models = models.for_system(sysm)
            except ValueError as exc:
                raise ValueError(f"controller {name!r}: {exc} (the plant's)") from None
    return e.build(sysm, plant, models, options_for(name, config or {}))


def make_controller(name: str, models: Any, config: ControllerConfig | None = None) -> Any:
    """Model controller `name` (an OCP controller or the multistage controller, `BENCH`) on
    `models` with a `ControllerConfig` (the multistage controller: its default
    `MultistageConfig`)."""
    e = entry(name)
    cls = e.ocp_class or e.bench_class
    if cls is None:
        raise ValueError(f"make_controller: {name!r} is a baseline; use build_controller")
    m = models.variant(e.variant) if e.variant else models
    if e.fixed:
        config = (config or ControllerConfig.for_system(system_of(m))).with_(**e.fixed)
    return cls(m, config)
