"""GEM-SMPC: nonlinear stochastic MPC with a learned generative uncertainty model.

Polynomial-chaos uncertainty propagation and a maximum-mean-discrepancy objective, applied
to ignition-timing and load control of a (virtual) HCCI engine. Numerics run in the Rust
core `gemsmpc._core`.
"""

from gemsmpc._core import __version__

__all__ = ["__version__"]
