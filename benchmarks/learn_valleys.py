"""Where a trained policy's gap lies: held-out moves grouped by how many of their 14 unit
coordinates are far from the per-move optimum's.

    python benchmarks/learn_valleys.py --policy RESULTS_DIR [--far 0.2] [--out FILE.json]

Reads the run's ``heldout.json`` (no evaluation): each trajectory's (B, C) is mapped back to the
policy box's unit coordinates (``learn.box_units``), and a coordinate counts as far where it
differs from the optimum's by more than ``--far`` (a fraction of the box's width). For each
count of far coordinates, the number of moves and their mean gap (the policy alone, and refined
where the run refined). Moves where the policy or the optimum is not strictly feasible are left
out. Also the mean distance per coordinate (B of the 7 joints, then C).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from baxter_jax import learn
from baxter_jax.util.info import run_info
from baxter_jax.util.io import write_json_atomic


def _units(rows: list[dict], prefix: str, box: str) -> np.ndarray:
    B = jnp.asarray([r[f"{prefix}B"] for r in rows])
    C = jnp.asarray([r[f"{prefix}C"] for r in rows])
    t_f = jnp.asarray([r["t_final_s"] for r in rows])
    u_B, u_C = learn.box_units(B, C, t_f, box)
    return np.concatenate([np.asarray(u_B), np.asarray(u_C)], axis=1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy", required=True, metavar="DIR", help="a `baxter-jax learn` folder"
    )
    parser.add_argument("--far", type=float, default=0.2, help="distance in units of the box width")
    parser.add_argument("--out", help="write the record here (JSON)")
    args = parser.parse_args(argv)
    if not 0.0 < args.far < 1.0:
        parser.error(f"--far must be in (0, 1), got {args.far}")
    folder = Path(args.policy)
    config = learn.LearnConfig.from_dict(json.loads((folder / "config.json").read_text())["config"])
    rows = json.loads((folder / "heldout.json").read_text())
    rows = [r for r in rows if r["feasible"] and r["optimum_feasible"]]
    if not rows:
        print("no move where both the policy and the optimum are feasible", file=sys.stderr)
        return 1
    box = config.policy.box
    policy, optimum = _units(rows, "", box), _units(rows, "optimum_", box)
    far = np.abs(policy - optimum) > args.far
    gap = np.array([r["gap_percent"] for r in rows], float)
    refined = np.array(
        [r["refined_gap_percent"] if r.get("refined_feasible") else np.nan for r in rows], float
    )
    groups = []
    for count in range(2 * learn.N + 1):
        chosen = far.sum(axis=1) == count
        if not chosen.any():
            continue
        ok = chosen & np.isfinite(refined)
        groups.append(
            {
                "far_coordinates": count,
                "moves": int(chosen.sum()),
                "mean_gap_percent": float(gap[chosen].mean()),
                "mean_refined_gap_percent": float(refined[ok].mean()) if ok.any() else None,
            }
        )
        refined_text = "" if not ok.any() else f", refined {refined[ok].mean():.2f} %"
        print(
            f"{count:2d} far coordinates: {chosen.sum():3d} moves, mean gap "
            f"{gap[chosen].mean():.2f} %{refined_text}",
            file=sys.stderr,
        )
    distance = np.abs(policy - optimum).mean(axis=0)
    print(
        "mean distance per coordinate (B then C):", np.round(distance, 3).tolist(), file=sys.stderr
    )
    record = {
        "benchmark": "learn-valleys",
        "policy": str(folder),
        "far": args.far,
        "moves": len(rows),
        "groups": groups,
        "mean_distance_per_coordinate": distance.tolist(),
        **run_info(),
    }
    if args.out:
        write_json_atomic(args.out, record)
        print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
