"""Writing a figure as a PNG: the one place the report's figures reach the disk."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def save_png(
    fig: Figure,
    path: str | os.PathLike[str],
    *,
    dpi: int,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Render `fig` on an Agg canvas (no pyplot state) into `path` (parents created)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=dpi, metadata=metadata)
    return out
