"""The optimal control problems as NLPs, and how they are solved.

- `pce`: polynomial-chaos sample sets and projections (built once, offline).
- `ocp`: the Rust NLPs (`SampleOcp` for PC/GEM-SMPC, `MeanOcp` for NMPC/Gaussian SMPC).
- `casadi_ref`: the same NLPs written in CasADi SX (the independent reference).
- `ipopt`: IPOPT through CasADi callbacks into the Rust NLPs, warm starts, defaults.
"""
