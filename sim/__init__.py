"""rhcast.sim: the simulated world (Poisson forest, robots, physics) and the co-simulation.

- :class:`World` (``reset(*, seed)``, ``step()``, ``set_targets``), :class:`StepInfo`
- :class:`WorldConfig` and its tables :class:`ForestConfig`, :class:`RobotConfig`,
  :class:`ChannelConfig` (TOML in and out, validated)
- :class:`Forest`, :func:`generate_forest`, :func:`place_robots`, :class:`RobotTeam`

See ``docs/world.md``.
"""

from rhcast.sim.config import (ChannelConfig, ConfigModel, ForestConfig, RobotConfig, TreeRadius,
                               WorldConfig)
from rhcast.sim.forest import ROBOT_CATEGORY, TREE_CATEGORY, Forest, generate_forest
from rhcast.sim.placement import place_robots
from rhcast.sim.robots import RobotTeam, arrival_time
from rhcast.sim.world import STREAMS, ResetNeeded, StepInfo, World

__all__ = [
    "World", "StepInfo", "STREAMS", "ResetNeeded",
    "ConfigModel", "WorldConfig", "ForestConfig", "RobotConfig", "ChannelConfig", "TreeRadius",
    "Forest", "generate_forest", "place_robots", "RobotTeam", "arrival_time",
    "TREE_CATEGORY", "ROBOT_CATEGORY",
]
