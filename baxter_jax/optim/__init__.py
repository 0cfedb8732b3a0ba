"""JAX-native optimizers for batched box-constrained problems (one interface for all).

Usage::

    from baxter_jax.optim import BoxProblem, ga, run
    problem = BoxProblem(lower, upper, fun)          # fun: (n, d) -> (n,)
    out = run(ga, key, problem, ga.Config(), max_steps=140)
    out.result.x, out.result.fun

    # an objective evaluated outside JAX (GA, CMA-ES): ask, evaluate, tell
    state = cmaes.init(key, problem, config)
    state, x = cmaes.ask(state, problem, config)     # x: (pop, d), original variables
    values = evaluate(cmaes.objective(state, problem), x)
    state = cmaes.tell(state, x, values, problem, config)
"""

from . import cmaes, ga, multistart
from .base import BoxProblem, Optimizer, Result, RunOutput, load_state, run, run_lanes, save_state

__all__ = [
    "BoxProblem",
    "Optimizer",
    "Result",
    "RunOutput",
    "cmaes",
    "ga",
    "load_state",
    "multistart",
    "run",
    "run_lanes",
    "save_state",
]
