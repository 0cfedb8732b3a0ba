"""JAX-native optimizers for batched box-constrained problems (one interface for all).

Usage::

    from baxter_jax.optim import BoxProblem, ga, run
    problem = BoxProblem(lower, upper, fun)          # fun: (n, d) -> (n,)
    out = run(ga, key, problem, ga.Config(), max_steps=140)
    out.result.x, out.result.fun
"""

from . import cmaes, ga, multistart
from .base import BoxProblem, Result, RunOutput, load_state, run, save_state

__all__ = [
    "BoxProblem",
    "Result",
    "RunOutput",
    "cmaes",
    "ga",
    "load_state",
    "multistart",
    "run",
    "save_state",
]
