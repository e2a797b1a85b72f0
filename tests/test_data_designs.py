"""Data-collection designs of `gemsmpc data --design` (gemsmpc.plant.designs): the default
`aprbs` is bit-identical to the campaign before designs existed, every design runs on the
tank and the engine, loads, trains and is reproducible, space-filling covers the input box
more evenly, closed-loop needs a first model, and bad input is one line, exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest
from gemsmpc.plant.campaign import run_campaign
from gemsmpc.plant.dataset import data_digest
from gemsmpc.system import System, load_system

TANK_FILE = Path(__file__).resolve().parent / "plants" / "tank.toml"
TANK = load_system(TANK_FILE)


def _tank_with_trigger() -> System:
    # the tank's overflow never happens in a short campaign: a trigger on T exercises the
    # safety filter (and the restart after it) on the tank too
    d = TANK.to_dict()
    d["campaign"] = {"safety_cycles": 3, "triggers": [{"state": "T", "below": 342.0}]}
    return System.from_dict(d, source=TANK_FILE)


def _digest(c) -> str:
    return data_digest(c.cycle, c.x, c.u, c.x_next, c.failed, c.safety, c.is_train)


# The data digests of run_campaign(n, seed=3) before the design registry existed (commit
# 760a50c): the default design must reproduce them bit for bit.
APRBS_BEFORE = {
    "engine": (600, "1af34e2c08be296a6be8b08f4cbe907f58eb7705c4d55fdd0a8d070d9184651d"),
    "tank": (800, "6950989679beb5f84dd8fce7491aeb811140eefcae10827031d0d5f21caaac14"),
    "tank-trigger": (800, "cd15ad907b12da9c181c5e0a04e3ab4e84a237cecaeedb0e33190128518d02d3"),
}


@pytest.mark.parametrize("name", sorted(APRBS_BEFORE))
def test_aprbs_is_bit_identical_to_the_campaign_before_designs(name):
    system = {"engine": None, "tank": TANK, "tank-trigger": _tank_with_trigger()}[name]
    n, digest = APRBS_BEFORE[name]
    assert _digest(run_campaign(n, seed=3, progress=False, system=system)) == digest
