"""The paper's own numbers for the shipped engine's study: the report quotes them beside
ours, labelled `PAPER_LABEL` (context, not targets: the paper's plant is its engine, its
hardware). Keyed by the controller table's names and the engine system's metric names."""

from __future__ import annotations

#: The paper's Tables teble:variance and teble:mean (its engine, its hardware).
PAPER_TABLE: dict[str, dict[str, float]] = {
    "nmpc": {
        "ca50_variance": 5.6541,
        "share_ca50_ge_13": 0.0217,
        "share_ca50_le_2": 0.00017,
        "rmse_ca50": 1.1410,
        "rmse_imep": 0.0933,
    },
    "gaussian": {
        "ca50_variance": 5.1725,
        "share_ca50_ge_13": 0.0102,
        "share_ca50_le_2": 0.0032,
        "rmse_ca50": 0.9141,
        "rmse_imep": 0.0788,
    },
    "pc": {
        "ca50_variance": 5.2215,
        "share_ca50_ge_13": 0.00017,
        "share_ca50_le_2": 0.0068,
        "rmse_ca50": 0.5632,
        "rmse_imep": 0.0964,
    },
    "gem": {
        "ca50_variance": 3.7025,
        "share_ca50_ge_13": 0.001,
        "share_ca50_le_2": 0.0042,
        "rmse_ca50": 0.3738,
        "rmse_imep": 0.0580,
    },
}
PAPER_GEM_SOLVE_TIME_S = 1.25
PAPER_LABEL = "measured on the paper's engine"
