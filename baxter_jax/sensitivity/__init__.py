"""Global sensitivity analysis of batched functions on a box.

- :func:`sobol_indices` / :func:`sobol_analyze` / :func:`sobol_design`: variance-based Sobol'
  indices (first order, Saltelli 2010; total, Jansen) with bootstrap confidence intervals.
- :func:`gradient_sensitivity`: derivative statistics and DGSM with the Sobol'-Kucherenko bound
  on the total index.
- :mod:`baxter_jax.sensitivity.plots`: PNG figures; :mod:`baxter_jax.sensitivity.analytic`:
  test functions with known indices (Ishigami, linear).

Plots are not imported here so that importing the package does not import matplotlib.
"""

from baxter_jax.sensitivity.gradient import (
    GradientResult,
    GradientStats,
    batched_value_and_grad,
    gradient_sensitivity,
)
from baxter_jax.sensitivity.sobol import (
    Design,
    SobolResult,
    sobol_analyze,
    sobol_design,
    sobol_indices,
)

__all__ = [
    "Design",
    "GradientResult",
    "GradientStats",
    "SobolResult",
    "batched_value_and_grad",
    "gradient_sensitivity",
    "sobol_analyze",
    "sobol_design",
    "sobol_indices",
]
