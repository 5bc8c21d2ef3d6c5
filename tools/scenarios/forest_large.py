"""forest-large: 100 robots, 2000 trees: the separation-target scenario at scale.

A 155 x 155 m box with the area per robot of forest-formation; robot 0 holds the message.

A plain script: copy it, edit the numbers in ``CONFIG`` (the same tables and fields as the
TOML scenario files, see docs/cosim.md), and run it::

    python forest_large.py [--seed S] [--policy rhc|open-loop|coverage] [--plot run.png]

``rhcast run forest-large`` runs the same configuration (``rhcast/sim/scenarios/forest-large.toml``).
"""

from __future__ import annotations

from rhcast.sim.scenario import ScenarioConfig
from rhcast.tools.cli_run import script_main

CONFIG = {
    "name": "forest-large",
    "physics_hz": 50.0,
    "source": 0,
    "forest": {"width": 155.0, "height": 155.0, "density": 0.08325, "radius": 0.3},
    "robots": {"count": 100, "radius": 0.25, "max_speed": 1.5, "max_accel": 1.0, "placement": "uniform"},
    "channel": {"range": 20.0, "beta_model": "constant", "beta": 1.0},
    "policy": {
        "kind": "rhc", "predictor": "rmc", "budget": "link", "mu": 2.0, "r": 0.5, "dt": 1.0, "max_iter": 6,
        "jacobian_hops": 1,
    },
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
