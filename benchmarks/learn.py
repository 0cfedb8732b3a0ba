"""Throughput of the amortized policy: inference plus the energy report of its trajectories.

    python benchmarks/learn.py [--config experiments/learn.toml] [--policy RESULTS_DIR]
                               [--batches 10000,100000,1000000] [--refine 0,30]
                               [--refine-heads best,all] [--chunk N]
                               [--choice-samples 201,101] [--fallback 0.015625]
                               [--repeats 3] [--out DIR]

For each batch size N: N random moves from the config's distribution (drawn on the device),
the policy's (B, C) and their `Evaluator.report` at 1201 samples (energy and strict
feasibility). Without refinement that is `learn.policy_report`: with K heads the best of the K
candidates (feasible first, then the constrained objective) on `--choice-samples` samples (default
the training's), and a second look on the fine grid for up to `--fallback` of the moves where the
chosen head is not feasible at 1201 samples. `--refine R` adds rows of `learn.solver`: the head
chosen at the training's samples, then R steps of projected Adam (`--refine-heads all`: every
head refined, the best of them and their starts kept at 1201 samples). The rows of one run share
their moves (the same keys), so their mean energies compare directly. All of it runs
as `lax.map` over chunks of `--chunk` moves (default: the evaluator's chunk size for the
device) inside one `jit`. Timed after a warm-up call (compile time reported apart), best of
`--repeats`. Parameters: a trained run's `params.npz` (`--policy`) or, without it, a fresh
initialization of the config's network (the rate does not depend on the values). One JSON
record (rows, device, versions, command) goes to `--out` (default benchmarks/results/).
"""

import argparse
import itertools
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import Move, learn, params
from baxter_jax.util.info import record_name, run_info
from baxter_jax.util.io import write_json_atomic


def policy_rate(
    policy,
    net,
    config,
    n: int,
    chunk: int,
    repeats: int,
    refine: int = 0,
    choice_samples: int | None = None,
    fallback: float = 0.0,
    refine_heads: str = "best",
) -> dict:
    """Moves/s of policy + report for n moves in chunks of `chunk` (n rounded up to chunks)."""
    ev = learn.evaluator_for(config, params.N_SAMPLES)
    weight = config.train.penalty_weight_J
    choice_samples = choice_samples or config.train.n_samples
    if refine:
        solve = learn.solver(
            policy,
            learn.evaluator_for(config, config.train.n_samples),
            refine,
            refine_heads=refine_heads,
            learning_rate=config.heldout.refine_learning_rate,
            penalty_weight_J=weight,
            final_evaluator=ev,
        )
    else:
        solve_report = learn.policy_report(
            policy,
            learn.evaluator_for(config, choice_samples),
            ev,
            penalty_weight_J=weight,
            fallback_fraction=fallback,
        )
    dtype = jnp.float64 if config.dtype == "float64" else jnp.float32
    chunk = min(chunk, n)
    n_chunks = math.ceil(n / chunk)

    @jax.jit
    def run(key):
        moves = config.moves.sample(key, n_chunks * chunk, dtype)
        stacked = jax.tree.map(lambda x: x.reshape((n_chunks, chunk) + x.shape[1:]), moves)

        def one(m: Move):
            if refine:
                B, C = solve(net, m)
                report = ev.report(B, C, m)
            else:
                report = solve_report(net, m)[2]
            return report.energy_J, report.feasible

        energy, feasible = jax.lax.map(one, stacked)
        return energy.reshape(-1), feasible.reshape(-1)

    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    jax.block_until_ready(run(key))
    first = time.perf_counter() - t0
    walls = []
    for i in range(repeats):
        t0 = time.perf_counter()
        energy, feasible = jax.block_until_ready(run(jax.random.fold_in(key, i + 1)))
        walls.append(time.perf_counter() - t0)
    wall = min(walls)
    moves = n_chunks * chunk
    return {
        "moves": moves,
        "heads": config.policy.heads,
        "refine_iterations": refine,
        "refine_heads": refine_heads if refine else None,
        "choice_samples": choice_samples,
        "fallback_fraction": None if refine else fallback,
        "chunk": chunk,
        "wall_s": wall,
        "moves_per_s": moves / wall,
        "first_call_s_incl_compile": first,
        "mean_energy_J": float(np.mean(np.asarray(energy, float))),
        "feasible_fraction": float(np.mean(np.asarray(feasible))),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="experiments/learn.toml")
    parser.add_argument("--quick", action="store_true", help="the config's [quick] network")
    parser.add_argument("--policy", metavar="DIR", help="a `baxter-jax learn` results folder")
    parser.add_argument("--batches", default="10000,100000,1000000")
    parser.add_argument("--refine", default="0", help="refinement iterations per row, e.g. 0,30")
    parser.add_argument(
        "--refine-heads",
        default="best",
        help="for refined rows: 'best' (the chosen head), 'all' (every head), or 'best,all'",
    )
    parser.add_argument("--chunk", type=int, help="moves per chunk (default: the evaluator's)")
    parser.add_argument(
        "--choice-samples",
        help="samples of the head choice per row, e.g. 201,101 (default: the training's)",
    )
    parser.add_argument(
        "--fallback",
        type=float,
        default=0.0,
        help="fraction of the moves that may get a second look at 1201 samples (0: none)",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--x64", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    if args.policy:
        policy, net, config = learn.load_policy(args.policy)
    else:
        config = learn.load_config(args.config, quick=args.quick)
        policy = learn.policy_of(config)
        net = policy.init(jax.random.PRNGKey(config.seed), jnp.dtype(config.dtype))
    chunk = args.chunk or learn.evaluator_for(config, params.N_SAMPLES).chunk_size
    rows = []
    batches = [int(float(b)) for b in args.batches.split(",")]
    choices = [int(c) for c in args.choice_samples.split(",")] if args.choice_samples else [None]
    refines = [int(r) for r in args.refine.split(",")]
    heads = args.refine_heads.split(",")
    for which in heads:
        if which not in learn.REFINE_HEADS:
            parser.error(f"--refine-heads: expected {list(learn.REFINE_HEADS)}, got {which!r}")
    for refine, which, choice, n in itertools.product(refines, heads, choices, batches):
        if refine and choice not in (None, config.train.n_samples):
            continue  # refinement rows choose at the training's samples
        if not refine and which != heads[0]:
            continue  # an unrefined row has no heads to refine: once
        row = policy_rate(
            policy, net, config, n, chunk, args.repeats, refine, choice, args.fallback, which
        )
        print(
            f"{row['moves']:>9} moves, {refine} refinement steps"
            f"{f' ({which} heads)' if refine else ''}, head chosen at "
            f"{row['choice_samples']} samples (chunk {row['chunk']}): "
            f"{row['moves_per_s']:.3e} moves/s, "
            f"{row['wall_s']:.3f} s, feasible {row['feasible_fraction']:.4f}, "
            f"mean energy {row['mean_energy_J']:.5f} J",
            file=sys.stderr,
        )
        rows.append(row)
    info = run_info()
    path = Path(args.out) / record_name("learn", info)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        path,
        {
            "benchmark": "policy inference + energy report (1201 samples)",
            "policy": args.policy or "fresh initialization",
            "config": config.to_dict(),
            "rows": rows,
            **info,
        },
    )
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
