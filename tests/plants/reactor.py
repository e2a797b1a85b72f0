"""A test plant for the ODE-model rows: the CSTR's physics (`gemsmpc.plant.cstr`) with its
ODE description (`gemsmpc.plant.cstr_mpc`), independent of the shipped CSTR system file.

`Reactor`: one step is RK4 over the sampling period at alpha = beta = 1 plus additive noise
on the concentrations (SIGMA mol/l per step, noise_dim 2). `QuietReactor`: no noise.
`NoOde`: the same plant without `ode()` (the ODE rows must refuse it)."""

from __future__ import annotations

import numpy as np
from gemsmpc.plant import cstr, cstr_mpc

SIGMA = 0.002


class Reactor:
    def mean(self, x, u):
        return cstr.integrate(np.asarray(x, float), np.asarray(u, float))

    def step(self, x, u, w):
        w = np.asarray(w, float)
        return self.mean(x, u) + SIGMA * np.array([w[0], w[1], 0.0, 0.0])

    def ode(self):
        return cstr_mpc.ode_model()


class QuietReactor(Reactor):
    def step(self, x, u, w):
        return self.mean(x, u)


class NoOde:
    def step(self, x, u, w):
        return cstr.integrate(np.asarray(x, float), np.asarray(u, float))
