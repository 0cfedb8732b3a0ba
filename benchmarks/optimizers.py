"""Every optimizer on every preset for several seeds with default budgets, in one process.

    python benchmarks/optimizers.py [--methods ga,cmaes,multistart] [--presets paper,paper-t5,strict]
                                    [--seeds 0,1,2] [--budget N] [--out FILE.json]

Each row is the `best.json` record of `baxter_jax.studies.optimization.optimize` without its full report:
best energy, coefficients, evaluations, wall time, strict feasibility. Compiled steps are reused
across seeds. A summary per (preset, method) gives the best of the seeds and the spread.
"""

import argparse
import json
import time

from baxter_jax.studies.optimization import optimize
from baxter_jax.util.info import run_info

KEEP = (
    "method",
    "preset",
    "seed",
    "best_energy_J",
    "saving_vs_nominal_percent",
    "B",
    "C",
    "evaluations",
    "gradient_evaluations",
    "wall_s",
    "feasible_strict",
    "references_J",
    "reason",
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--methods", default="ga,cmaes,multistart")
    parser.add_argument("--presets", default="paper,paper-t5,strict")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--budget", type=int)
    parser.add_argument("--out")
    args = parser.parse_args()
    rows, summary = [], []
    t0 = time.perf_counter()
    for preset in args.presets.split(","):
        for method in args.methods.split(","):
            runs = []
            for seed in (int(s) for s in args.seeds.split(",")):
                record = optimize(method, preset, seed, args.budget, progress=False)
                row = {k: record.get(k) for k in KEEP}
                runs.append(row)
                print(
                    json.dumps(
                        {
                            k: row[k]
                            for k in (
                                "preset",
                                "method",
                                "seed",
                                "best_energy_J",
                                "evaluations",
                                "wall_s",
                                "feasible_strict",
                            )
                        }
                    ),
                    flush=True,
                )
                rows.append(row)
                _write(args.out, rows, summary, t0)
            energies = [r["best_energy_J"] for r in runs]
            best = min(runs, key=lambda r: r["best_energy_J"])
            summary.append(
                {
                    "preset": preset,
                    "method": method,
                    "best_energy_J": best["best_energy_J"],
                    "best_seed": best["seed"],
                    "spread_J": max(energies) - min(energies),
                    "evaluations_per_run": [r["evaluations"] for r in runs],
                    "wall_s_per_run": [r["wall_s"] for r in runs],
                    "feasible_strict": best["feasible_strict"],
                    "B": best["B"],
                    "C": best["C"],
                }
            )
    for s in summary:
        print(
            f"{s['preset']:>9} {s['method']:>10}: best {s['best_energy_J']:.4f} J (seed {s['best_seed']}, "
            f"spread {s['spread_J']:.4f} J), strict-feasible {s['feasible_strict']}"
        )
    _write(args.out, rows, summary, t0)


def _write(path: str | None, rows: list, summary: list, t0: float) -> None:
    """(Re)write the record after every run, so an interrupted study keeps what it finished."""
    if path:
        record = {**run_info(), "total_wall_s": time.perf_counter() - t0, "summary": summary}
        with open(path, "w") as f:
            json.dump({**record, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
