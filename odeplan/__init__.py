"""odeplan: model-predictive latent planning with ODEWorld.

The world model and the planner live here (torch). Low-level tracking is in
``controllers`` and the MuJoCo tasks in ``sims``; only ``odeplan.cli`` imports
those, lazily, inside the commands that need them.
"""

from odeplan.exceptions import OdeplanError, UsageError

__version__ = "0.1.0"
__all__ = ["OdeplanError", "UsageError", "__version__"]
