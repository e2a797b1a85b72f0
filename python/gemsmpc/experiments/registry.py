"""Build a study's controllers by name.

"nmpc", "gaussian", "pc", "gem" are the paper's four controllers (`gemsmpc.controllers`),
built from the trained models directory; "oracle" is the labelled baseline of
`gemsmpc.experiments.oracle` (it knows the plant's f and needs no models).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from gemsmpc.experiments.plant import Plant

F64 = npt.NDArray[np.float64]

#: Study name -> class name in `gemsmpc.controllers`.
CONTROLLER_CLASSES: dict[str, str] = {
    "nmpc": "NMPC",
    "gaussian": "GaussianSMPC",
    "pc": "PCSMPC",
    "gem": "GEMSMPC",
}

#: Display names (report tables and figures).
DISPLAY_NAMES: dict[str, str] = {
    "nmpc": "NMPC",
    "gaussian": "Gaussian SMPC",
    "pc": "PC-SMPC",
    "gem": "GEM-SMPC",
    "oracle": "ORACLE (knows f)",
    "openloop": "OPEN LOOP (true trim)",
}


class Controller(Protocol):
    """The controllers' interface: `solve(x (3,), reference (2,)) -> Solution`, `reset()`."""

    def solve(self, x: F64, reference: F64) -> Any: ...

    def reset(self) -> None: ...


def controllers_available() -> tuple[bool, str]:
    """(True, "") if `gemsmpc.controllers` provides the four controllers, else (False, why)."""
    try:
        import gemsmpc.controllers as mod
    except ImportError as exc:
        return False, f"gemsmpc.controllers is not part of this build ({exc})"
    missing = [c for c in CONTROLLER_CLASSES.values() if not hasattr(mod, c)]
    if missing:
        return False, f"gemsmpc.controllers lacks {', '.join(missing)}"
    return True, ""


def build_controller(
    name: str, plant: Plant, models_dir: str | Path | None, config: dict[str, Any]
) -> Controller:
    """Controller `name` for this plant, models directory and config.

    # Errors
    ValueError if the name is unknown, the controllers are not available, or a model
    controller gets no models directory.
    """
    if name == "oracle":
        from gemsmpc.experiments.oracle import OracleController

        return OracleController(plant, **config.get("oracle", {}))
    if name == "openloop":
        from gemsmpc.experiments.oracle import OpenLoopController

        return OpenLoopController(plant)
    if name not in CONTROLLER_CLASSES:
        raise ValueError(f"unknown controller {name!r}")
    ok, why = controllers_available()
    if not ok:
        raise ValueError(f"controller {name!r}: {why}")
    if models_dir is None:
        raise ValueError(f"controller {name!r} needs a models directory (--models)")
    import gemsmpc.controllers as mod

    options = {**config.get("*", {}), **config.get(name, {})}
    return _construct(mod, name, Path(models_dir), options)


def _construct(mod: Any, name: str, models_dir: Path, options: dict[str, Any]) -> Controller:
    """Construct controller `name` of `gemsmpc.controllers` from the models directory.

    `options` are ControllerConfig fields (changes to the paper defaults).
    """
    from gemsmpc.models import load_models

    models = load_models(models_dir)
    config = None
    if options:
        base = mod.ControllerConfig()
        config = (
            base.with_(**options) if hasattr(base, "with_") else mod.ControllerConfig(**options)
        )
    if hasattr(mod, "make_controller"):
        return mod.make_controller(name, models, config)  # type: ignore[no-any-return]
    return getattr(mod, CONTROLLER_CLASSES[name])(models, config)  # type: ignore[no-any-return]


#: Files of a models directory that do not decide any number (figures, logs).
_NOT_HASHED = (".png", ".pdf", ".svg", ".html", ".log", ".md")


def models_hash(models_dir: str | Path | None) -> str:
    """sha256 over the relative paths and bytes of the models directory's files.

    Figures and logs are left out (they do not decide a number). "" for None.

    # Errors
    FileNotFoundError if the directory does not exist; ValueError if it holds no files.
    """
    if models_dir is None:
        return ""
    root = Path(models_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"models directory {root} does not exist")
    h = hashlib.sha256()
    files = sorted(
        p for p in root.rglob("*") if p.is_file() and p.suffix.lower() not in _NOT_HASHED
    )
    if not files:
        raise ValueError(f"models directory {root} holds no model files")
    for p in files:
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()
