"""Refinement variants of a trained policy on its own held-out moves, against its recorded optimum.

    python benchmarks/learn_refine.py --policy RESULTS_DIR [--refine 100] [--heads best,all]
                                      [--out FILE.json]

For each number of refinement steps R and each ``heads`` setting, ``learn.solver(policy, 201
samples, R, refine_heads=...)`` with the final ranking at 1201 samples, on the moves of the
run's ``heldout.json``: ``best`` refines the head the policy chooses, ``all`` refines every head
and keeps the best of the heads and their refinements. The best point known of a move is the
lowest strictly feasible energy among the run's per-move optimum (``optimum_energy_J``) and
every variant judged here, as ``learn.evaluate_heldout`` counts its refined policy among the
optimum's candidates; each row gives the mean, median, 90th percentile and largest gap to it
over the moves where the variant is strictly feasible, the feasible count, the moves whose best
point is feasible and the variant is not, and how many moves the variant beat the recorded
optimum on. The row of the run's own settings (its ``heldout.refine_*``) reproduces its
``refined_energy_J`` (checked, to float32 rounding on another device).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import learn, params
from baxter_jax.util.info import run_info
from baxter_jax.util.io import write_json_atomic


def _judged(solve, final):
    """The 1201-sample report of the solver's trajectories, one jitted program."""
    return jax.jit(lambda net, moves: final.report(*solve(net, moves), moves))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy", required=True, metavar="DIR", help="a `baxter-jax learn` folder"
    )
    parser.add_argument("--refine", default="100", help="refinement steps per row, e.g. 30,100")
    parser.add_argument("--heads", default="best,all", help="'best', 'all' or 'best,all'")
    parser.add_argument("--out", help="write the record here (JSON)")
    args = parser.parse_args(argv)
    heads = args.heads.split(",")
    for which in heads:
        if which not in learn.REFINE_HEADS:
            parser.error(f"--heads: expected {list(learn.REFINE_HEADS)}, got {which!r}")
    policy, net, config = learn.load_policy(args.policy)
    rows_in, moves = learn.load_heldout(args.policy, jnp.dtype(config.dtype))
    recorded = np.array([r["optimum_energy_J"] for r in rows_in], float)
    recorded_ok = np.array([r["optimum_feasible"] for r in rows_in], bool)
    grad_ev = learn.evaluator_for(config, config.train.n_samples)
    final = learn.evaluator_for(config, params.N_SAMPLES)
    h = config.heldout
    variants = []
    for steps in (int(r) for r in args.refine.split(",")):
        for which in heads:
            solve = learn.solver(
                policy,
                grad_ev,
                steps,
                refine_heads=which,
                learning_rate=h.refine_learning_rate,
                penalty_weight_J=config.train.penalty_weight_J,
                final_evaluator=final,
            )
            t0 = time.perf_counter()
            report = jax.block_until_ready(_judged(solve, final)(net, moves))
            wall = time.perf_counter() - t0
            energy = np.asarray(report.energy_J, float)
            variants.append((steps, which, energy, np.asarray(report.feasible, bool), wall))
    best = np.where(recorded_ok, recorded, np.inf)
    for _, _, energy, ok, _ in variants:
        best = np.minimum(best, np.where(ok, energy, np.inf))
    best_ok = np.isfinite(best)
    reference = np.where(best_ok, best, np.nan)
    rows = []
    for steps, which, energy, ok, wall in variants:
        # over the moves where the variant is feasible (no number where it is nowhere)
        stats = learn._gap_stats(100.0 * (energy - reference) / reference, ok, best_ok)
        row = {
            "refine_iterations": steps,
            "refine_heads": which,
            "moves": len(rows_in),
            "feasible": int(ok.sum()),
            "missed_where_best_feasible": np.flatnonzero(best_ok & ~ok).tolist(),
            "below_recorded_optimum": int(np.sum(ok & recorded_ok & (energy < recorded))),
            "gap_mean_percent": stats["mean_gap_percent"],
            "gap_median_percent": stats["median_gap_percent"],
            "gap_p90_percent": stats["p90_gap_percent"],
            "gap_max_percent": stats["max_gap_percent"],
            "wall_s_incl_compile": wall,
        }
        if (
            steps == h.refine_iterations
            and which == h.refine_heads
            and "refined_energy_J" in rows_in[0]
        ):
            own = np.array([r["refined_energy_J"] for r in rows_in], float)
            row["max_rel_diff_to_the_runs_refined_energy"] = float(
                np.max(np.abs(energy - own) / own)
            )
        rows.append(row)
        gaps = (
            "no move feasible"
            if row["gap_mean_percent"] is None
            else f"gap mean {row['gap_mean_percent']:.3f} % (median {row['gap_median_percent']:.3f}"
            f", p90 {row['gap_p90_percent']:.2f}, max {row['gap_max_percent']:.2f})"
        )
        print(
            f"{steps} steps, {which} heads: feasible {row['feasible']}/{row['moves']}, {gaps}, "
            f"below the recorded optimum on {row['below_recorded_optimum']}, {wall:.1f} s",
            file=sys.stderr,
        )
    record = {
        "benchmark": "learn-refine-heads",
        "policy": args.policy,
        "best_known_feasible": int(best_ok.sum()),
        "rows": rows,
        **run_info(),
    }
    if args.out:
        write_json_atomic(args.out, record)
        print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
