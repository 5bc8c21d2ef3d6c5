"""forest-patrol: 15 robots guard home sites and spread a message by visiting each other.

Home sites 15 m apart in a 60 x 60 m forest, out of each other's 10 m radio range; the
controller's rates become visit frequencies realised by a deficit-counter schedule.

A plain script: copy it, edit the numbers in ``CONFIG`` (the same tables and fields as the
TOML scenario files, see docs/cosim.md), and run it::

    python forest_patrol.py [--seed S] [--policy rhc|open-loop|coverage] [--plot run.png]

``rhcast run forest-patrol`` runs the same configuration (``rhcast/sim/scenarios/forest-patrol.toml``).
"""

from __future__ import annotations

from rhcast.sim.scenario import ScenarioConfig
from rhcast.tools.cli_run import script_main

CONFIG = {
    "name": "forest-patrol",
    "physics_hz": 50.0,
    "source": 0,
    "forest": {"width": 60.0, "height": 60.0, "density": 0.1389, "radius": 0.3},
    "robots": {"count": 15, "radius": 0.25, "max_speed": 1.5, "max_accel": 1.0, "placement": "uniform"},
    "channel": {"range": 10.0, "beta_model": "constant", "beta": 0.2},
    "policy": {"kind": "rhc", "predictor": "rmc", "budget": "link", "mu": 0.08, "r": 0.04, "dt": 5.0},
    "mapping": {
        "kind": "patrol", "sensing_radius": 8.0, "coverage_resolution": 0.5, "tau_c": 4.0,
        "contact_distance": 1.5, "detour": 1.3, "utilisation": 0.5, "success": "hazard", "credit_cap": 2.0,
    },
    "run": {
        "duration": 900.0, "start": "anchors", "record_hz": 10.0, "seed": 0, "stop_when_informed": True,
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
