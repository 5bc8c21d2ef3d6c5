"""forest-formation: 15 robots relay a message through a Poisson forest by separation targets.

The robots cover a 60 x 60 m box (500 trees expected) from their coverage anchors; robot 0
holds the message. The controller's rates become separation targets: a pair asked for a
higher rate closes in (closer robots see each other more often, but cover less).

A plain script: copy it, edit the numbers in ``CONFIG`` (the same tables and fields as the
TOML scenario files, see docs/cosim.md), and run it::

    python forest_formation.py [--seed S] [--policy rhc|open-loop|coverage] [--plot run.png]

``rhcast run forest-formation`` runs the same configuration (``rhcast/sim/scenarios/forest-formation.toml``).
"""

from __future__ import annotations

from rhcast.sim.scenario import ScenarioConfig
from rhcast.tools.cli_run import script_main

CONFIG = {
    "name": "forest-formation",
    "physics_hz": 50.0,
    "source": 0,
    "forest": {"width": 60.0, "height": 60.0, "density": 0.1389, "radius": 0.3},
    "robots": {"count": 15, "radius": 0.25, "max_speed": 1.5, "max_accel": 1.0, "placement": "uniform"},
    "channel": {"range": 20.0, "beta_model": "constant", "beta": 1.0},
    "policy": {"kind": "rhc", "predictor": "rmc", "budget": "link", "mu": 2.0, "r": 0.5, "dt": 1.0},
    "mapping": {
        "kind": "formation", "sensing_radius": 8.0, "coverage_resolution": 0.5, "gap": 0.5, "w_anchor": 1.0,
        "w_link": 100.0, "omega_floor": 0.01, "bound": "average", "feedback_gain": 5.0, "replan_hz": 5.0,
    },
    "run": {
        "duration": 120.0, "start": "anchors", "record_hz": 10.0, "seed": 0, "stop_when_informed": True,
        "informed_bounds": True,
    },
}


def config() -> ScenarioConfig:
    """The scenario as a validated :class:`~rhcast.sim.scenario.ScenarioConfig`."""
    return ScenarioConfig.from_dict(CONFIG)


def main(argv: list[str] | None = None) -> int:
    """Run the scenario once and print its summary (``--seed``, ``--policy``, ``--plot PATH``)."""
    return script_main(config(), argv, description=__doc__.splitlines()[0])


if __name__ == "__main__":
    raise SystemExit(main())
