"""The head choice on a coarser grid: held-out gap and feasibility of a trained K-head policy.

    python benchmarks/learn_choice.py --policy RESULTS_DIR [--choice-samples 201,101,51]
                                      [--fallback 0,0.015625,1] [--out FILE.json]

For each number of choice samples and fallback fraction, ``learn.policy_report`` on the run's
held-out moves (the moves of its ``heldout.json``): the head chosen on the coarse grid, a second
look at 1201 samples for up to that fraction of the moves where the chosen head is not strictly
feasible. Each row gives the mean, median and largest gap to the run's per-move optimum (its
``optimum_energy_J``) over the moves where both are strictly feasible, the feasible count, and
the moves whose optimum is feasible and the policy's trajectory is not. The row at the
training's samples without fallback is the run's own choice (its ``energy_J``, checked).
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import learn, params
from baxter_jax.util.info import run_info
from baxter_jax.util.io import write_json_atomic


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy", required=True, metavar="DIR", help="a `baxter-jax learn` folder"
    )
    parser.add_argument("--choice-samples", default="201,101,51")
    parser.add_argument("--fallback", default="0,0.015625,1")
    parser.add_argument("--out", help="write the record here (JSON)")
    args = parser.parse_args(argv)
    policy, net, config = learn.load_policy(args.policy)
    rows_in, moves = learn.load_heldout(args.policy, jnp.dtype(config.dtype))
    optimum = np.array([r["optimum_energy_J"] for r in rows_in], float)
    optimum_ok = np.array([r["optimum_feasible"] for r in rows_in], bool)
    own = np.array([r["energy_J"] for r in rows_in], float)
    final = learn.evaluator_for(config, params.N_SAMPLES)
    rows = []
    for samples in (int(c) for c in args.choice_samples.split(",")):
        for fraction in (float(f) for f in args.fallback.split(",")):
            solve = learn.policy_report(
                policy,
                learn.evaluator_for(config, samples),
                final,
                penalty_weight_J=config.train.penalty_weight_J,
                fallback_fraction=fraction,
            )
            report = jax.jit(solve)(net, moves)[2]
            energy = np.asarray(report.energy_J, float)
            ok = np.asarray(report.feasible, bool)
            both = ok & optimum_ok
            gap = 100.0 * (energy[both] - optimum[both]) / optimum[both]
            row = {
                "choice_samples": samples,
                "fallback_fraction": fraction,
                "feasible": int(ok.sum()),
                "moves": len(rows_in),
                "missed_where_optimum_feasible": np.flatnonzero(optimum_ok & ~ok).tolist(),
                "gap_mean_percent": float(np.mean(gap)),
                "gap_median_percent": float(np.median(gap)),
                "gap_max_percent": float(np.max(gap)),
            }
            if samples == config.train.n_samples and fraction == 0:
                row["max_rel_diff_to_the_runs_energy"] = float(np.max(np.abs(energy - own) / own))
            rows.append(row)
            print(
                f"choice at {samples} samples, fallback {fraction:g}: feasible {row['feasible']}/"
                f"{row['moves']}, gap mean {row['gap_mean_percent']:.3f} % (median "
                f"{row['gap_median_percent']:.3f}, max {row['gap_max_percent']:.2f}), missed "
                f"{row['missed_where_optimum_feasible']}",
                file=sys.stderr,
            )
    record = {"benchmark": "learn-head-choice", "policy": args.policy, "rows": rows, **run_info()}
    if args.out:
        write_json_atomic(args.out, record)
        print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
