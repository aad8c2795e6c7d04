"""T-MCL: trajectory-wise multiple choice learning for dynamics generalization (NeurIPS 2020).

The core algorithm: environments, dynamics models, the oracle loss, the planner. No Ray, no MLflow.
Importing ``tmcl`` registers the gymnasium ids of the six environments.
"""

from . import envs  # noqa: F401  (registers the gymnasium ids)

__version__ = "0.1.0"
