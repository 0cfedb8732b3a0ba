"""`baxter-jax simulate`: one trajectory executed by Baxter's PD loop in MuJoCo, measured."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from baxter_jax import params
from baxter_jax.choices import CONTROLLERS, DEFAULT_CONTROLLER
from baxter_jax.cli.common import add_device_options, positive_float, seven_floats
from baxter_jax.util.io import mark_non_finite, optional_new_results_dir, write_json_atomic


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `baxter-jax simulate`."""
    parser = subparsers.add_parser(
        "simulate",
        help="execute one trajectory under Baxter's PD loop in MuJoCo (energy, tracking, collision)",
        description="Run one S-curve trajectory in closed loop in C MuJoCo (the scene of "
        "assets/baxter_scene.xml: arm, motors, hand, target object) and measure the energy, "
        "tracking, saturation and the target object's collision. --out DIR (a new folder) gets "
        "result.json and the figures; --render adds Fig. 10-style snapshots, --video a GIF.",
    )
    add_device_options(parser)
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--coeffs",
        choices=tuple(params.COEFFICIENT_SETS),
        help="a named set: the study's nominal (Table 4, default) or its optima (Table 5)",
    )
    source.add_argument(
        "--B", type=seven_floats, metavar="b1,...,b7", help="explicit B (needs --C)"
    )
    source.add_argument(
        "--trajectory",
        metavar="FILE.json",
        help="a coefficient file exported by `reproduce` or `optimize` (B, C and its task)",
    )
    parser.add_argument("--C", type=seven_floats, metavar="c1,...,c7", help="explicit C (with --B)")
    parser.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=DEFAULT_CONTROLLER,
        help="pd, pd-gravity (default: PD + holding torque, as Baxter does) or pd-feedforward",
    )
    parser.add_argument(
        "--dt",
        type=positive_float,
        default=params.SIM_TIMESTEP_S,
        metavar="S",
        help="physics step (s)",
    )
    parser.add_argument(
        "--hold-hz",
        type=positive_float,
        metavar="HZ",
        help=f"hold the reference at this rate (e.g. {params.REFERENCE_HOLD_HZ:g}, the CSV's); "
        "default: evaluated every step",
    )
    parser.add_argument(
        "--clearance",
        type=float,
        default=params.OBJECT_CLEARANCE_M,
        metavar="M",
        help=f"the object's gap to the hand at the goal pose (m, default {params.OBJECT_CLEARANCE_M})",
    )
    parser.add_argument(
        "--render", action="store_true", help="snapshots at t = 2, 5, 6, 7 s (needs --out)"
    )
    parser.add_argument(
        "--video", action="store_true", help="an animated GIF of the run (needs --out)"
    )
    parser.add_argument("--out", metavar="DIR", help="results folder (new or empty)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.set_defaults(handler=run)
    return parser


def _coefficients(args: argparse.Namespace):
    """(label, B, C, Task) of the command line's trajectory source."""
    from baxter_jax.energy import Task

    if (args.B is None) != (args.C is None):
        raise ValueError("--B and --C go together (7 values each)")
    if args.trajectory is not None:
        with open(args.trajectory) as fh:
            record = json.load(fh)
        if "B" not in record or "C" not in record:
            raise ValueError(f"{args.trajectory} holds no coefficients (keys B and C)")
        task = record.get("task") or {}
        task = Task(
            start_deg=task.get("start_deg", params.START_DEG),
            end_deg=task.get("end_deg", params.END_DEG),
            t_final_s=task.get("t_final_s", params.T_FINAL_S),
        )
        return record.get("label") or Path(args.trajectory).stem, record["B"], record["C"], task
    if args.B is not None:
        return "explicit", args.B, args.C, Task()
    name = args.coeffs or "nominal"
    B, C = params.COEFFICIENT_SETS[name]
    return name, B, C, Task()


def _write_folder(
    out: Path, args: argparse.Namespace, label: str, task: Any, result: dict, rollout: Any
) -> None:
    """Figures (torques, power, optional snapshots and GIF) and result.json into the claimed folder."""
    from baxter_jax.physics.scene import scene_model
    from baxter_jax.pipeline import sim_figures
    from baxter_jax.studies.simulation import simulate_rollout
    from baxter_jax.util.info import run_info

    figures = {"torques": "torques.png", "power": "power.png"}
    runs = {label: rollout}
    shadow = None
    if label != "nominal":
        shadow = simulate_rollout(
            *params.COEFFICIENT_SETS["nominal"],
            controller=args.controller,
            dt=args.dt,
            task=task,
            clearance_m=args.clearance,
            hold_hz=args.hold_hz,
        )[1]
        runs["nominal"] = shadow
    result["torque_rms_difference_Nm"] = sim_figures.plot_torque_comparison(
        rollout, out / figures["torques"]
    )
    sim_figures.plot_power_comparison(runs, out / figures["power"])
    mj = scene_model(clearance_m=args.clearance)
    if args.render:
        figures["snapshots"] = "snapshots.png"
        sim_figures.render_snapshots(
            mj,
            rollout,
            shadow if shadow is not None else rollout,
            out / figures["snapshots"],
            labels=(label, "nominal"),
        )
    if args.video:
        figures["video"] = "motion.gif"
        sim_figures.write_gif(mj, rollout, shadow, out / figures["video"])
    result["files"] = figures
    write_json_atomic(out / "result.json", mark_non_finite({**result, **run_info()}))


def run(args: argparse.Namespace) -> int:
    """`baxter-jax simulate`: run, measure, write the folder, print a summary or one JSON object."""
    from baxter_jax.studies.simulation import simulate_rollout
    from baxter_jax.util.info import run_info

    if (args.render or args.video) and args.out is None:
        raise ValueError("--render and --video write files: give a results folder with --out DIR")
    label, B, C, task = _coefficients(args)
    with optional_new_results_dir(args.out) as claim:  # claimed before any work, released after
        result, rollout = simulate_rollout(
            B,
            C,
            controller=args.controller,
            dt=args.dt,
            task=task,
            clearance_m=args.clearance,
            hold_hz=args.hold_hz,
        )
        result = {"label": label, **result}
        if claim is not None:
            _write_folder(claim.path, args, label, task, result, rollout)
    if args.json:
        print(json.dumps(mark_non_finite({**result, **run_info()}), allow_nan=False))
        return 0
    col = result["collision"]
    print(
        f"{label} under {args.controller}, dt {args.dt:g} s: measured {result['measured_energy_J']:.4f} J, "
        f"model {result['model_energy_J']:.4f} J ({result['energy_difference_percent']:+.4f} % vs the "
        f"model on the step grid)"
    )
    print(
        "max tracking error (deg): "
        + ", ".join(f"{v:.4f}" for v in result["max_tracking_error_deg"])
        + f"; saturated steps {result['saturated_steps']}"
    )
    if col["first_contact_s"] is None:
        print(
            f"target object: no contact (smallest gap {1e3 * col['min_hand_clearance_m']:.1f} mm)"
        )
    else:
        print(
            f"target object: hit at {col['first_contact_s']:.3f} s, peak force "
            f"{col['peak_contact_force_N']:.2f} N, moved {1e3 * col['object_displacement_m']:.1f} mm"
        )
    if args.out is not None:
        print(f"results in {args.out}")
    return 0
