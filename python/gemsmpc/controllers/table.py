"""The controller table: every controller the package knows, in one place.

One entry per controller: its study name, the label of tables and figures, its colour, whether
it needs the trained models, whether it is one of the paper's four, and its constructor.
Adding a controller is one entry here (and its module). Everything else (the study's list of
known names, the CLI's choices and help, the report's labels and colours, the benchmark's
default set) reads this table.

Controller options (`--controller-config`, `StudySettings.controller_config`) are a dict
`{name or "*": {option: value}}`. For the model controllers the options are
`ControllerConfig` fields (nested ones as dicts, e.g. `{"ipopt": {"max_iter": 100}}`) and
`"*"` applies to all of them; a baseline takes its own keyword arguments (`oracle`:
`weight_u`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gemsmpc.controllers.base import Controller
from gemsmpc.controllers.baselines import OpenLoopController, OracleController
from gemsmpc.controllers.config import ControllerConfig
from gemsmpc.controllers.mean import NMPC, GaussianSMPC
from gemsmpc.controllers.sample import GEMSMPC, PCSMPC
from gemsmpc.plant.interface import Plant

#: build(plant, models or None, options) -> controller
Builder = Callable[[Plant, Any, dict[str, Any]], Controller]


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


def _ocp_entry(name: str, label: str, colour: str, cls: type, help: str) -> ControllerEntry:
    """The row of an OCP controller class: its options are `ControllerConfig` fields."""

    def build(plant: Plant, models: Any, options: dict[str, Any]) -> Controller:
        config = ControllerConfig().with_(**options) if options else None
        return cls(models, config)  # type: ignore[no-any-return]

    return ControllerEntry(name, label, colour, build, paper=True, help=help, ocp_class=cls)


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
        ControllerEntry("oracle", "ORACLE (knows f)", "#7f7f7f",
                        lambda plant, _m, opts: OracleController(plant, **opts),
                        needs_models=False,
                        help="labelled baseline: inverts the engine's true f"),
        ControllerEntry("openloop", "OPEN LOOP (true trim)", "#9467bd",
                        lambda plant, _m, _opts: OpenLoopController(plant),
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
#: The OCP controllers (`make_controller`, `gemsmpc bench`).
OCP: tuple[str, ...] = tuple(n for n, e in TABLE.items() if e.ocp_class is not None)


def entry(name: str) -> ControllerEntry:
    """The table row of `name`; ValueError naming the known controllers otherwise."""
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
    """The options of controller `name` from a `{name or "*": {...}}` dict."""
    if entry(name).needs_models:
        return {**config.get("*", {}), **config.get(name, {})}
    return dict(config.get(name, {}))


def check_config(config: Mapping[str, Any]) -> None:
    """ValueError unless every key of `config` is "*" or a controller name and every value
    a dict."""
    for key, value in config.items():
        if key != "*" and key not in TABLE:
            raise ValueError(
                f"controller config: key {key!r} names no controller "
                f"(use \"*\" or one of {', '.join(NAMES)})"
            )
        if not isinstance(value, dict):
            raise ValueError(f"controller config: {key!r} must map to an object of options")


def build_controller(
    name: str, plant: Plant, models: Any, config: Mapping[str, Any] | None = None
) -> Controller:
    """Controller `name` on `plant` with `models` (a `gemsmpc.models.Models`, a models
    directory, or None for a baseline) and the options of `config` for it.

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
    return e.build(plant, models, options_for(name, config or {}))


def make_controller(name: str, models: Any, config: ControllerConfig | None = None) -> Any:
    """OCP controller `name` (a model controller) on `models` with a `ControllerConfig`."""
    e = entry(name)
    if e.ocp_class is None:
        raise ValueError(f"make_controller: {name!r} is a baseline; use build_controller")
    return e.ocp_class(models, config)
