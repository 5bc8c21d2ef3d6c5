"""rhcast: receding-horizon control of information broadcast in stochastic robot networks.

Subpackages (each a top-level folder of the repository, mapped into this namespace):

- :mod:`rhcast.comms`   propagation models (exact CTMC, robust moment closure, stochastic SI)
- :mod:`rhcast.control` receding-horizon controller and baselines
- :mod:`rhcast.sim`     pymunk co-simulation
- :mod:`rhcast.logs`    MCAP logs and rerun replay
- :mod:`rhcast.tools`   command line, paper reproduction, benchmarks
"""

from rhcast.errors import ConfigError, ExactLimitError, InputError, PatternWarning, RhcastError

__version__ = "0.1.0"

__all__ = ["RhcastError", "InputError", "ConfigError", "ExactLimitError", "PatternWarning", "__version__"]
