"""The CSTR's ODE description for the rows that know the model (`gemsmpc.plant.ode`): the
rhs of `gemsmpc.plant.cstr`, the uncertain parameters α, β with do-mpc's scenario values,
the sampling period, and do-mpc's published MPC setup of the example.

Source of the setup: do-mpc, ``examples/CSTR/template_mpc.py`` (https://github.com/do-mpc/
do-mpc, read at commit 90e0d7ada888a4cc75ea3769214de5105764c640, release 5.1.1; LGPL-3, so
this is our own description of the published settings, no code of it):

- ``n_horizon = 20``, ``n_robust = 1``, ``t_step = 0.005`` h, orthogonal collocation
  (radau, degree 2, one finite element);
- scaling ``T_R``, ``T_K``: 100, ``Q_dot``: 2000, ``F``: 100 (C_a, C_b unscaled);
- objective ``mterm = lterm = (C_b − 0.6)²``, move penalty ``F``: 0.1, ``Q_dot``: 1e-3; the
  target 0.6 is the tracked reference of the system (its schedule), here C_b's;
- bounds C_a, C_b ∈ [0.1, 2], T_R ≥ 50, T_K ∈ [50, 140], F ∈ [5, 100], Q_dot ∈ [−8500, 0]
  (hard; the system's boxes), T_R ≤ 140 as a soft constraint
  (``set_nl_cons('T_R', ..., ub=140, soft_constraint=True, penalty_term_cons=1e2)``);
- uncertainty ``alpha = [1, 1.05, 0.95]``, ``beta = [1, 1.1, 0.9]`` (9 scenarios, the first
  values nominal; the example's simulator runs α = β = 1).

The names are the CSTR system's (ca, cb, tr, tk; f, qdot, `systems/cstr.toml`).
"""

from __future__ import annotations

from gemsmpc.plant import cstr
from gemsmpc.plant.ode import OdeModel, PublishedMpc, SoftBound, UncertainParameter

SOURCE = ("do-mpc examples/CSTR/template_mpc.py at 90e0d7ada888a4cc75ea3769214de5105764c640 "
          "(do-mpc 5.1.1)")

#: do-mpc's scenario values of α and β (nominal first).
ALPHA = (1.0, 1.05, 0.95)
BETA = (1.0, 1.1, 0.9)

PUBLISHED = PublishedMpc(
    n_horizon=20,
    n_robust=1,
    lterm={"cb": 1.0},
    mterm={"cb": 1.0},
    rterm={"f": 0.1, "qdot": 1e-3},
    soft=(SoftBound("tr", "upper", 140.0, 1e2),),
    scaling={"tr": 100.0, "tk": 100.0, "qdot": 2000.0, "f": 100.0},
    discretisation={"state_discretization": "collocation", "collocation_type": "radau",
                    "collocation_deg": 2, "collocation_ni": 1},
    source=SOURCE,
)


def ode_model() -> OdeModel:
    """The CSTR's `OdeModel` (module doc)."""
    return OdeModel(
        rhs=cstr.rhs,
        t_step=cstr.T_STEP,
        parameters=(UncertainParameter("alpha", 1.0, ALPHA),
                    UncertainParameter("beta", 1.0, BETA)),
        published=PUBLISHED,
        source="do-mpc examples/CSTR/template_model.py (gemsmpc.plant.cstr)",
    )
