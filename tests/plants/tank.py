"""A user's plant for the tests: a heated, gravity-drained tank (imports nothing of gemsmpc).

State x = (h [m], T [K]): the level and the temperature of the tank; input u = (F [m³/min]),
the inflow of water at T_IN; noise w (1,) standard normal, additive on the level. One step is
one minute (explicit Euler):

    h' = h + F − C·sqrt(h) + SIGMA·w
    T' = T + F/(A·h)·(T_IN − T) − K·(T − T_AMB)
"""

from __future__ import annotations

import numpy as np

A = 1.0  # tank cross-section [m²]
C = 0.5  # outflow coefficient [m^2.5/min]
K = 0.05  # heat loss rate [1/min]
T_IN = 350.0  # inflow temperature [K]
T_AMB = 290.0  # ambient temperature [K]
SIGMA = 0.02  # level noise [m]


class Tank:
    """The tank as a plant: step, mean, steady_state (shapes (2,), (1,), (1,))."""

    def mean(self, x, u):
        h, t = float(x[0]), float(x[1])
        f = float(u[0])
        hp = max(h, 1e-6)
        return np.array([h + f - C * np.sqrt(hp), t + f / (A * hp) * (T_IN - t) - K * (t - T_AMB)])

    def step(self, x, u, w):
        return self.mean(x, u) + np.array([SIGMA * float(w[0]), 0.0])

    def steady_state(self, u):
        f = float(u[0])
        h = (f / C) ** 2
        a = f / (A * h)
        return np.array([h, (a * T_IN + K * T_AMB) / (a + K)])


class NoArgs:
    """Not instantiable without arguments."""

    def __init__(self, size):
        self.size = size

    def step(self, x, u, w):
        return np.zeros(2)


class NoStep:
    """Has no step method."""

    def mean(self, x, u):
        return np.zeros(2)


class WrongShape(Tank):
    """Its step returns three values for two states."""

    def step(self, x, u, w):
        return np.zeros(3)


class NonFinite(Tank):
    """Its step returns NaN."""

    def step(self, x, u, w):
        return np.array([np.nan, 300.0])


class Bare:
    """A plant without mean or steady_state (the oracle must refuse it)."""

    def step(self, x, u, w):
        return np.asarray(x, dtype=float) * 0.9 + 0.1 * np.array([1.0, 320.0])


NOT_A_CLASS = 3
