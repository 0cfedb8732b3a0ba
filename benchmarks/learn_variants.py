"""Training variants of the amortized policy, judged on the same held-out moves (docs/learning.md).

    python benchmarks/learn_variants.py NAME ['{"policy": {"output": "sigmoid"}}']

A reduced config for the CPU (3 x 128 units, one head, 2000 steps of 64 moves, 201 samples per
gradient), the JSON argument merged over it (the TOML's keys). The 32 held-out moves' optimum (8
uniform starts + the box centre, 100 relaxed + 200 strict iterations) is computed once and
cached in ``--cache`` (default /tmp/learn_variants_optimum.npz); each variant's optimum is the
better of it and 200 strict iterations from the policy's own trajectory (``learn.solver``: with
K heads the best head at 201 samples). Prints RESULT lines: feasibility, gap mean / median / 90th
percentile / max (%), training wall time; one more per ``--refine`` count and learning rate
(the policy refined by that many projected-Adam steps). ``--save FILE.npz`` keeps the trained
parameters, and a later run with the same file judges them again without training.
"""

import argparse
import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import learn
from baxter_jax.optim import load_state, save_state

BASE = {
    "policy": {"hidden": [128, 128, 128], "heads": 1},
    "train": {
        "steps": 2000,
        "batch_size": 64,
        "learning_rate": 1e-3,
        "warmup_steps": 50,
        "n_samples": 201,
    },
    "heldout": {"n_moves": 32},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name")
    parser.add_argument("overrides", nargs="?", default="{}")
    parser.add_argument("--cache", default="/tmp/learn_variants_optimum.npz")
    parser.add_argument(
        "--refine",
        default="",
        help="comma-separated iteration counts: also judge the policy refined by that many "
        "projected-Adam steps (learn.solver, 201-sample gradients)",
    )
    parser.add_argument("--refine-lr", default="0.01", help="comma-separated learning rates")
    parser.add_argument("--save", help="the trained parameters (.npz): written, or read if there")
    args = parser.parse_args()
    cfg = learn.LearnConfig.from_dict(learn._merge(BASE, json.loads(args.overrides)))
    g_ev = learn.evaluator_for(cfg, 201)
    f_ev = learn.evaluator_for(cfg, 1201)
    moves = learn.heldout_moves(cfg)
    m = cfg.heldout.n_moves
    cache = Path(args.cache)
    if not cache.exists():
        r = learn.optimize_moves(
            g_ev,
            f_ev,
            moves,
            jax.random.PRNGKey(7),
            starts=8,
            relaxed_iterations=100,
            strict_iterations=200,
            initial=learn.center_lanes(m),
        )
        np.savez(cache, u=np.asarray(r["u"]), obj=np.asarray(r["objective_J"]))
    ref = np.load(cache)
    policy = learn.policy_of(cfg)
    saved = Path(args.save) if args.save else None
    t0 = time.time()
    if saved is not None and saved.exists():  # judge a variant trained before, again
        net = load_state(saved, policy.init(jax.random.PRNGKey(0)))
        state = {"distill_wall_s": 0.0}
    else:
        state = learn.train(cfg)
        net = state["net"]
        if saved is not None:
            save_state(saved, net)
    wall = time.time() - t0
    u_heads = policy.to_units(policy.raw_candidates(net, moves))  # (M, K, 14)
    head = learn._best_head(g_ev, u_heads, moves, cfg.policy.box, cfg.train.penalty_weight_J)
    u_pol = jnp.take_along_axis(u_heads, head[:, None, None], axis=1)[:, 0]  # as learn.solver
    print(f"moves per head: {np.bincount(np.asarray(head), minlength=cfg.policy.heads)}")
    refined = learn.optimize_moves(
        g_ev,
        f_ev,
        moves,
        jax.random.PRNGKey(8),
        starts=0,
        relaxed_iterations=0,
        strict_iterations=200,
        initial=u_pol[:, None],
    )

    def report(u):
        B, C = learn.box_coefficients(u[:, :7], u[:, 7:], moves.t_final_s, cfg.policy.box)
        return f_ev.report(B, C, moves)

    rp, rr, rf = report(u_pol), report(jnp.asarray(ref["u"])), report(refined["u"])
    e_p, e_r, e_f = (np.asarray(x.energy_J) for x in (rp, rr, rf))
    f_p, f_r, f_f = (np.asarray(x.feasible) for x in (rp, rr, rf))
    better = np.asarray(refined["objective_J"]) < ref["obj"]
    e_opt, f_opt = np.where(better, e_f, e_r), np.where(better, f_f, f_r)
    both = f_p & f_opt
    gap = 100 * (e_p - e_opt) / e_opt
    g = gap[both]
    print(
        f"RESULT {args.name}: train wall {wall:.0f} s (distillation targets "
        f"{state['distill_wall_s']:.0f} s); policy feasible {f_p.sum()}/{m}, optimum "
        f"{f_opt.sum()}/{m}; gap mean {g.mean():.2f} median {np.median(g):.2f} p90 "
        f"{np.percentile(g, 90):.2f} max {g.max():.2f} %",
        flush=True,
    )

    for n, lr in itertools.product(
        [int(x) for x in args.refine.split(",") if x], [float(x) for x in args.refine_lr.split(",")]
    ):
        solve = jax.jit(learn.solver(policy, g_ev, n, learning_rate=lr, final_evaluator=f_ev))
        rn = f_ev.report(*solve(net, moves), moves)
        e_n, f_n = np.asarray(rn.energy_J), np.asarray(rn.feasible)
        gn = (100 * (e_n - e_opt) / e_opt)[f_n & f_opt]
        print(
            f"RESULT {args.name} refined {n} steps (lr {lr}): feasible "
            f"{f_n.sum()}/{m}; gap mean {gn.mean():.2f} median {np.median(gn):.2f} p90 "
            f"{np.percentile(gn, 90):.2f} max {gn.max():.2f} %",
            flush=True,
        )


if __name__ == "__main__":
    main()
