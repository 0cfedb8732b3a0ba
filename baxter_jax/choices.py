"""The names of the library's choices and the runners' defaults: plain data, no JAX or MuJoCo.

This module is the one owner of each of them; the modules that implement a choice re-export its
names (``baxter_jax.physics.dynamics.BACKENDS``, ``baxter_jax.problem.PRESETS``, ...). The command
line builds its parser (choices, defaults, help) from here, so `baxter-jax --help` and an argument
error import neither JAX nor MuJoCo.
"""

from __future__ import annotations

# Inverse-dynamics backends (physics/dynamics.py). 'rnea-pallas' is the rnea model evaluated by the
# fused kernel (physics/pallas_kernel.py): its torques are rnea's, its energy report is one Pallas
# kernel per block of candidates.
BACKENDS: tuple[str, ...] = ("mjx", "rnea", "lagrange", "rnea-pallas")
# Energy measures (energy.py): abs, sum of |tau qd| (the study's); positive, positive work only.
ENERGY_MEASURES: tuple[str, ...] = ("abs", "positive")
# Formulation presets (problem.py).
PRESETS: tuple[str, ...] = ("paper", "paper-t5", "strict")
# Control laws of the closed loop (physics/closed_loop.py); the default is Baxter's own.
CONTROLLERS: tuple[str, ...] = ("pd", "pd-gravity", "pd-feedforward")
DEFAULT_CONTROLLER = "pd-gravity"
# The optimizers of one optimization run: the keys of studies/optimization.py's METHODS, in order.
OPTIMIZERS: tuple[str, ...] = ("ga", "cmaes", "multistart")
# The sensitivity study (studies/sensitivity.py's METHODS, FUNCTIONS and SAMPLINGS).
SENSITIVITY_METHODS: tuple[str, ...] = ("gradient", "sobol")
SENSITIVITY_FUNCTIONS: tuple[str, ...] = ("energy", "ishigami")
SENSITIVITY_SAMPLINGS: tuple[str, ...] = ("sobol", "uniform")

# The studies' steps per dispatch (optim.base.run's block_steps): one compiled while_loop runs up
# to this many generations (or multistart blocks) and sends their metrics back at once; a block
# also ends at every checkpoint. On a GPU a generation of the study is far shorter than a dispatch
# and its device-to-host sync; on the CPU a block costs nothing extra.
DEFAULT_BLOCK_STEPS = 50
# An optimization run's checkpoint interval: a kill loses at most this much work (and one block).
# By time, not steps: a GPU runs a step in a millisecond or two and a save costs about 20 ms (the
# state read back, four files synced), so the old save every 10 steps took half of a CMA-ES run's
# 1.6 s on an H200.
DEFAULT_CHECKPOINT_SECONDS = 10.0
