"""`baxter-jax learn`: train the amortized trajectory policy and judge it on held-out moves."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any

from baxter_jax.cli.common import add_device_options
from baxter_jax.util.io import claim_results_dir


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `baxter-jax learn`."""
    parser = subparsers.add_parser(
        "learn",
        help="train an MLP policy move -> (B, C) on the constrained energy (results folder)",
        description="Train the amortized trajectory policy of CONFIG (experiments/learn.toml), "
        "compare it with per-move optima on held-out moves, write a results folder. Progress "
        "goes to stderr; --json prints the summary on stdout.",
    )
    add_device_options(parser)
    parser.add_argument(
        "config", nargs="?", metavar="CONFIG.toml", help="the config (optional with --resume)"
    )
    parser.add_argument("--quick", action="store_true", help="apply the config's [quick] table")
    parser.add_argument("--out", metavar="DIR", help="results folder (new; default results/...)")
    parser.add_argument(
        "--resume", metavar="DIR", help="continue the training stored in DIR, then evaluate"
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    parser.set_defaults(handler=run)
    return parser


def _config(args: argparse.Namespace):
    """The LearnConfig of CONFIG.toml, or the one stored in the --resume folder."""
    from baxter_jax.studies.learn import LearnConfig, load_config

    if args.resume is None:
        if args.config is None:
            raise ValueError("learn needs CONFIG.toml (or --resume DIR)")
        return load_config(args.config, quick=args.quick)
    path = Path(args.resume) / "config.json"
    if not path.is_file():
        raise ValueError(f"--resume {args.resume}: no config.json there")
    stored = LearnConfig.from_dict(json.loads(path.read_text())["config"])
    if args.config is not None and load_config(args.config, quick=args.quick) != stored:
        raise ValueError(f"--resume {args.resume}: {args.config} differs from the stored config")
    return stored


def run(args: argparse.Namespace) -> int:
    """Run `baxter-jax learn`; exit status 0."""
    from baxter_jax.studies.learn import run_learn

    if args.resume is not None and args.out is not None:
        raise ValueError("give --out or --resume, not both")
    config = _config(args)
    if args.resume is not None:
        folder = Path(args.resume)
    else:
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S")
        folder = Path(args.out or f"results/{config.name}-{stamp}")

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    # claimed before any work: a new folder, or a learn run to resume (never overwritten)
    with claim_results_dir(folder, "learn", resume=args.resume is not None):
        summary = run_learn(config, folder, resume=args.resume is not None, log=log)
    h = summary["heldout"]

    def gap(stats: dict) -> str:
        mean, median = stats["mean_gap_percent"], stats["median_gap_percent"]
        return "no move feasible" if mean is None else f"{mean:.2f} % (median {median:.2f} %)"

    log(
        f"{folder}: held-out mean gap {gap(h)} over "
        f"{h['policy_feasible_where_optimum_feasible']} moves; policy feasible on "
        f"{h['policy_feasible']}/{h['moves']}, optimum on {h['optimum_feasible']}/{h['moves']}"
    )
    if "refined" in h:
        r = h["refined"]
        which = "every head" if r.get("heads") == "all" else "the chosen head"
        log(
            f"refined by {r['iterations']} projected-Adam steps ({which}): mean gap {gap(r)}, "
            f"feasible on {r['feasible']}/{h['moves']}"
        )
    if args.json:
        print(json.dumps({"out": str(folder), **summary}, indent=1))
    return 0
