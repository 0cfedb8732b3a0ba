"""`report.md` of a results folder: the study's numbers beside ours, every one read from the results.

:func:`write_report` turns the data of ``results.json`` (written by
:func:`baxter_jax.pipeline.runner.run_experiment`) into Markdown tables; the study's figures come from
:mod:`baxter_jax.params` (docs/study.md), ours from the results. Sections whose stage did not run are
left out. The explanations name the cause of each difference (docs/model.md, docs/cost-and-constraints.md, docs/study.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from baxter_jax import params
from baxter_jax.studies.common import feasible
from baxter_jax.studies.identify import study_section
from baxter_jax.studies.simulation import report_section

__all__ = ["write_report"]

METHOD_LABELS = {"ga": "GA", "cmaes": "CMA-ES", "multistart": "multistart (exact gradients)"}
PRESET_NOTES = {
    "paper": "box of Eqs. 11-15 only (the study's formulation)",
    "paper-t5": "the rounded box B in [0.009, 0.025], C in [2.4, 4.1] that Table 5 suggests",
    "strict": "box of Eqs. 11-15 + torque and velocity limits + arrival within 0.5 deg at t_f",
}


def _f(x: float | None, digits: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _pct(new: float, old: float) -> float:
    return 100.0 * (1.0 - new / old)


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines + [""]


def _header(results: dict[str, Any]) -> list[str]:
    cfg = results["config"]
    prov = results["provenance"]
    dev = prov["device"]
    v = prov["versions"]
    stages = results.get("stages", {})
    task = cfg["task"]
    lines = [
        f"# {cfg['name']}: study vs ours",
        "",
        cfg["description"],
        "",
        f"- Date (UTC): {prov['date_utc']}; command: `{prov['command']}`",
        (
            f"- Device: {dev['device_count']} x {dev['device_kind']} ({dev['backend']}); "
            f"baxter_jax {v['baxter_jax']}, jax {v['jax']}, mujoco {v['mujoco']}, "
            f"mujoco-mjx {v['mujoco-mjx']}"
        ),
        (
            f"- Task: t_f = {task['t_final_s']:g} s, {task['n_samples']} samples, spring k = "
            f"{task['spring_stiffness_N_m']:.6g} N/m, energy measure '{task['energy_measure']}'; "
            f"optimizations and sensitivities in {cfg['numerics']['dtype']} with the "
            f"'{cfg['numerics']['backend']}' backend, every reported energy re-evaluated in float64"
        ),
        f"- Wall time: {results.get('total_wall_s', 0.0):.1f} s in all, up to the report; per "
        "stage (independent stages run side by side): "
        + ", ".join(f"{k} {s['wall_s']:.1f} s" for k, s in stages.items()),
        "",
    ]
    if len(results.get("parts", [])) > 1:
        lines.insert(-1, f"- Run in {len(results['parts'])} parts (interrupted and resumed)")
    return lines


def _study_task(results: dict[str, Any]) -> bool:
    """Whether the run's move is the study's (start, end, t_f), so its numbers compare."""
    task = results["config"]["task"]
    return (
        tuple(task["start_deg"]) == params.START_DEG
        and tuple(task["end_deg"]) == params.END_DEG
        and task["t_final_s"] == params.T_FINAL_S
    )


def _references(results: dict[str, Any]) -> list[str]:
    refs = results["references"]
    nominal = refs["nominal"]["energy_J"]
    if not _study_task(results):
        rows = [
            [name, _f(refs[name]["energy_J"]), "yes" if feasible(refs[name]) else "no"]
            for name in ("nominal", "paper-ga", "paper-gs", "nominal-no-spring")
        ]
        return [
            "## The study's coefficient sets on this task (float64)",
            "",
            (
                "This is not the study's move (start, end or t_f differ), so the study's energies do "
                "not apply; its coefficient sets are evaluated on this task for scale."
            ),
            "",
            *_table(["coefficients", "energy (J)", "strict-feasible"], rows),
        ]
    rows = [
        ["nominal (Table 4)", _f(params.STUDY_NOMINAL_ENERGY_J), _f(nominal), "-"],
        [
            "Table 5 GA optimum",
            _f(params.STUDY_GA_ENERGY_J),
            _f(refs["paper-ga"]["energy_J"]),
            (
                f"{_pct(refs['paper-ga']['energy_J'], nominal):.2f} (study: "
                f"{_pct(params.STUDY_GA_ENERGY_J, params.STUDY_NOMINAL_ENERGY_J):.2f}, printed 20.027)"
            ),
        ],
        [
            "Table 5 GS optimum",
            _f(params.STUDY_GS_ENERGY_J),
            _f(refs["paper-gs"]["energy_J"]),
            (
                f"{_pct(refs['paper-gs']['energy_J'], nominal):.2f} (study: "
                f"{_pct(params.STUDY_GS_ENERGY_J, params.STUDY_NOMINAL_ENERGY_J):.2f}, printed 20.03)"
            ),
        ],
        ["nominal without the spring", "-", _f(refs["nominal-no-spring"]["energy_J"]), "-"],
    ]
    lines = ["## Energies of the study's trajectories in our model (float64)", ""]
    lines += _table(["trajectory", "study (J)", "ours (J)", "saving vs nominal (%)"], rows)
    lines += [
        "Strict-feasible (torque, velocity, arrival): "
        + ", ".join(
            f"{k} {'yes' if feasible(refs[k]) else 'no'}"
            for k in ("nominal", "paper-ga", "paper-gs")
        )
        + ".",
        "",
        (
            "Why ours differ: the spring stiffness is not published, so it is calibrated to make the "
            "nominal energy equal the study's 29.771 J (docs/model.md) — the nominal row agrees by "
            "construction. The study's Table 5 coefficients save only "
            f"{_pct(refs['paper-ga']['energy_J'], nominal):.1f} % in our model instead of 20.3 %: the "
            "study's spring model and link COMs are unpublished, and the energy depends on them "
            "(without the spring the nominal costs "
            f"{refs['nominal-no-spring']['energy_J']:.2f} J), so its optimum is not ours."
        ),
        "",
    ]
    return lines


def _optimize(results: dict[str, Any]) -> list[str]:
    summary = results["optimize"]
    runs = results["optimize_runs"]
    refs = results["references"]
    seeds = results["config"]["optimize"]["seeds"]
    lines = [
        f"## Optimal energies (best of {len(seeds)} seed{'s' if len(seeds) > 1 else ''}, float64)",
        "",
    ]
    rows = []
    for preset, s in summary.items():
        for method, m in s["methods"].items():
            rows.append(
                [
                    preset,
                    METHOD_LABELS[method],
                    _f(m["energy_J"]),
                    f"{m['saving_vs_nominal_percent']:.2f}",
                    "yes" if m["feasible_strict"] else "no",
                    ", ".join(_f(e) for e in m["seed_energies_J"]),
                    f"{m['evaluations_mean']:.0f}"
                    + (
                        f" + {m['gradient_evaluations_mean']:.0f} gradients"
                        if m["gradient_evaluations_mean"]
                        else ""
                    ),
                    f"{m['wall_s_mean']:.1f}",
                ]
            )
        rows.append(
            [
                preset,
                "**spread of the methods**",
                f"{s['spread_percent']:.3f} %",
                "",
                "",
                "",
                "",
                "",
            ]
        )
    lines += _table(
        [
            "preset",
            "method",
            "energy (J)",
            "saving (%)",
            "strict-feasible",
            "per seed (J)",
            "evaluations / run",
            "wall / run (s)",
        ],
        rows,
    )
    if _study_task(results):
        lines += [
            f"The study: GA {params.STUDY_GA_ENERGY_J} J, GlobalSearch {params.STUDY_GS_ENERGY_J} J "
            f"(savings {_pct(params.STUDY_GA_ENERGY_J, params.STUDY_NOMINAL_ENERGY_J):.2f} % and "
            f"{_pct(params.STUDY_GS_ENERGY_J, params.STUDY_NOMINAL_ENERGY_J):.2f} % from its own "
            "energies). Ours vs its Table 5 in our model: "
            + "; ".join(
                f"{p} best {s['best_energy_J']:.4f} J vs Table 5 GA "
                f"{refs['paper-ga']['energy_J']:.4f} J "
                f"({'lower' if s['best_energy_J'] < refs['paper-ga']['energy_J'] else 'HIGHER'})"
                for p, s in summary.items()
            )
            + ".",
            "",
        ]
    lines += [
        "Presets: " + "; ".join(f"`{p}`: {PRESET_NOTES[p]}" for p in summary) + ".",
        "",
    ]
    if (
        "paper" in summary
        and not summary["paper"]["methods"][summary["paper"]["best_method"]]["feasible_strict"]
    ):
        best = summary["paper"]["methods"][summary["paper"]["best_method"]]
        arrival = runs[f"paper/{summary['paper']['best_method']}/seed{best['best_seed']}"][
            "report"
        ]["arrival_error_deg"]
        worst = max(range(params.N_JOINTS), key=lambda j: arrival[j])
        lines += [
            (
                "The `paper` optimum is not strict-feasible: the box alone lets B and C sit at their "
                "lower bounds, where joints end short of their targets at t_f (the box-corner "
                f"loophole of docs/cost-and-constraints.md; here {params.JOINT_NAMES[worst].upper()} misses by "
                f"{arrival[worst]:.2f} deg), which saves energy by not finishing the move. "
                "`strict` closes it."
            ),
            "",
        ]
    # coefficients
    lines += ["## Coefficients: Table 5 vs ours", ""]
    header = [
        "set",
        *[f"B {j}" for j in params.JOINT_NAMES],
        *[f"C {j}" for j in params.JOINT_NAMES],
    ]
    rows = [
        ["study GA (Table 5)", *params.PAPER_GA_B, *params.PAPER_GA_C],
        ["study GS (Table 5)", *params.PAPER_GS_B, *params.PAPER_GS_C],
    ]
    for preset, s in summary.items():
        m = s["methods"][s["best_method"]]
        rows.append(
            [
                f"ours, {preset} ({METHOD_LABELS[s['best_method']]})",
                *(f"{b:.4f}" for b in m["B"]),
                *(f"{c:.4f}" for c in m["C"]),
            ]
        )
    lines += _table(header, rows)
    # cost
    lines += ["## Cost: evaluations and wall time", ""]
    rows = [
        [
            "study GA (MATLAB)",
            params.STUDY_GA_EVALUATIONS,
            f"{params.STUDY_GA_WALL_S:.0f}",
            f"{params.STUDY_GA_WALL_S / params.STUDY_GA_EVALUATIONS:.3f}",
        ],
        [
            "study GlobalSearch (MATLAB)",
            params.STUDY_GS_EVALUATIONS,
            f"{params.STUDY_GS_WALL_S:.0f}",
            f"{params.STUDY_GS_WALL_S / params.STUDY_GS_EVALUATIONS:.3f}",
        ],
    ]
    for preset, s in summary.items():
        for method, m in s["methods"].items():
            n = m["evaluations_mean"] + m["gradient_evaluations_mean"]
            rows.append(
                [
                    f"ours {METHOD_LABELS[method]}, {preset}",
                    f"{n:.0f}",
                    f"{m['wall_s_mean']:.1f}",
                    f"{m['wall_s_mean'] / n:.2e}",
                ]
            )
    lines += _table(["run", "evaluations (+ gradients)", "wall (s)", "s per evaluation"], rows)
    lines += [
        (
            "The study's GA reported 20 400 evaluations although 200 x 140 = 28 000: it stopped at "
            "about generation 102 (docs/study.md). Ours runs the full 140 generations (plus the initial "
            "population) unless its stall test fires. Wall times include compilation."
        ),
        "",
    ]
    return lines


def _sensitivity(results: dict[str, Any]) -> list[str]:
    sens = results["sensitivity"]
    presets = sorted({v["preset"] for v in sens.values()}, key=list(PRESET_NOTES).index)
    lines = [
        "## Sensitivity",
        "",
        "The study: dE/dB dominates dE/dC, and B1, B2 (S0, S1) dominate.",
        "",
    ]
    measures = (  # (record, measure, description): the table's row order per preset
        ("gradient", "scaled_mean_abs", "mean abs dE/du (u = 1e4 B, 1e2 C)"),
        ("sobol", "total", "total Sobol' index"),
        ("gradient", "raw_mean_abs", "mean abs dE/dx (raw B, C)"),
    )
    rows = []
    for preset in presets:
        for key, measure, description in measures:
            rec = sens.get(f"{preset}/{key}")
            if rec is None:
                continue
            claims = rec["claims"][measure]
            rows.append(
                [
                    preset,
                    description,
                    ", ".join(rec["rankings"][measure][:5]),
                    f"{claims['b_share']:.2f}",
                    "yes" if claims["b_dominates_c"] else "no",
                    "yes" if claims["b1_b2_dominate"] else "no",
                    rec["n_evaluations"],
                ]
            )
    lines += _table(
        [
            "preset",
            "measure",
            "top 5",
            "share of B",
            "B dominates C",
            "B1, B2 top two",
            "evaluations",
        ],
        rows,
    )
    lines += [
        (
            "Why measures can disagree: a raw derivative dE/dB is per unit of B, and B is of order "
            "1e-2, so raw gradients favour the B's; per unit of the study's scaled variables, or as "
            "a share of the variance of E over the box (Sobol'), the exponents C weigh differently. "
            "The study does not say which measure its claims rest on, so all three are shown."
        ),
        "",
    ]
    return lines


def _stepsize(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Finite-difference step size",
        "",
        (
            "The study: h = 1e-2 cut GlobalSearch iterations by > 80 % and changed the optimum by "
            "< 8.5e-4 %; iterations rose at 1e-5."
        ),
        "",
    ]
    for preset, rec in results["stepsize"].items():
        lines += [f"### `{preset}`", ""]
        rows = [
            [
                r["label"],
                r["iterations_total"],
                r["evaluations"],
                _f(r["best_energy_J"], 6),
                f"{100 * r['relative_change_vs_exact']:+.2e}",
                f"{r['wall_s']:.1f}",
            ]
            for r in rec["rows"]
        ]
        lines += _table(
            [
                "h",
                "iterations",
                "evaluations",
                "best energy (J)",
                "change vs exact (%)",
                "wall (s)",
            ],
            rows,
        )
        lines += [rec["text"].replace("\n", "\n\n"), ""]
        lines += [f"![step size, {preset}]({rec['folder']}/stepsize.png)", ""]
    lines += [
        (
            "Why ours differ: with exact gradients available the step size only matters for the "
            "finite-difference comparison; the outcome depends on the starting points, the "
            "tolerances and the solver (our projected BFGS vs fmincon's SQP), which the study does "
            "not fully specify."
        ),
        "",
    ]
    return lines


def _figures(results: dict[str, Any]) -> list[str]:
    plots = results.get("plots", {})
    if not plots:
        return []
    lines = ["## Figures", ""]
    captions = {
        "energies": "Energies, study vs ours",
        "convergence": "Convergence of the optimizers (study Figs. 4, 9, 15)",
        "trajectories": "Joint angles and velocities, nominal vs optimal (study Figs. 5-6)",
        "torques": "Joint torques (study Fig. 3 analogue)",
        "power": "Instantaneous power per joint (study Fig. 13)",
    }
    for name, path in plots.items():
        kind, _, preset = name.partition("-")
        caption = captions.get(kind, kind) + (f", `{preset}`" if preset else "")
        lines += [f"![{caption}]({path})", "", f"*{caption}*", ""]
    pngs = {
        "sobol": ("sobol.png", "Sobol' indices"),
        "gradient": ("gradient_scaled.png", "gradients"),
    }
    for rec in results.get("sensitivity", {}).values():
        png, what = pngs[rec["method"]]
        caption = f"Sensitivity, {what}, `{rec['preset']}` (study Figs. 7-8)"
        lines += [f"![{caption}]({rec['folder']}/{png})", "", f"*{caption}*", ""]
    return lines


def _trajectories(results: dict[str, Any]) -> list[str]:
    exported = results.get("trajectories")
    if not exported:
        return []
    rate = results["config"]["export"]["rate_hz"]
    lines = [
        "## Exported trajectories",
        "",
        (
            f"Coefficients (JSON) and t, q, qd, qdd, tau per joint at {rate:g} Hz (CSV, rad and SI "
            "units) for every optimum and reference:"
        ),
        "",
    ]
    lines += [
        f"- {name}: [{e['json']}]({e['json']}), [{e['csv']}]({e['csv']})"
        for name, e in exported.items()
    ]
    return lines + [""]


def _experiment(results: dict[str, Any]) -> list[str]:
    """The simulated experiment's section (its numbers and causes) and its figures."""
    record = results["experiment"]
    lines = [*report_section(record).splitlines(), ""]
    for caption, path in record.get("figures", {}).items():
        target = f"{record['folder']}/{path}"
        lines += [
            f"![{caption}]({target})"
            if target.endswith((".png", ".gif"))
            else f"- {caption}: `{target}`",
            "",
        ]
    return lines


def _identify(results: dict[str, Any]) -> list[str]:
    """Which model explains the study's numbers (the identify stage; docs/identification.md)."""
    record = results["identify"]
    if "not_applicable" in record:
        return [
            "## Which model explains the study's numbers",
            "",
            f"Not run: {record['not_applicable']}.",
            "",
        ]
    lines = [*study_section(record), ""]
    cfg = record["config"]
    lines += [
        (
            f"Identification: {cfg['n_starts']} Levenberg-Marquardt starts x "
            f"{cfg['n_iterations']} iterations per family on {cfg['n_samples']} samples "
            f"(float64); every number in `{record['folder']}/` (identified.json, run.json)."
        ),
        "",
        f"![Per-joint energy shares]({record['folder']}/{record['files']['plot']})",
        "",
    ]
    return lines


def write_report(results: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write report.md from results.json's data; returns the path."""
    lines = _header(results)
    if "references" in results:
        lines += _references(results)
    if results.get("optimize"):
        lines += _optimize(results)
    if results.get("sensitivity"):
        lines += _sensitivity(results)
    if results.get("stepsize"):
        lines += _stepsize(results)
    if results.get("experiment"):
        lines += _experiment(results)
    if results.get("identify"):
        lines += _identify(results)
    lines += _figures(results)
    lines += _trajectories(results)
    path = Path(path)
    path.write_text("\n".join(lines))
    return path
