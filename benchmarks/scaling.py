"""Multi-device scaling of batched energy evaluation and of a GA run (data parallel over candidates).

    python benchmarks/scaling.py [--platform cpu|gpu] [--devices 1,2,4] [--batches 1000,4000,16000]
        [--grad-batches 1000,4000] [--weak-batch 2000] [--ga-population 2000]
        [--ga-generations 3] [--dtype float32] [--backend rnea] [--chunk-size N]
        [--grad-chunk-size N] [--per-device-chunks] [--out-dir benchmarks/results] [--plot]
    python benchmarks/scaling.py --replot benchmarks/results/scaling-<device>-<date>.json

Every device count runs in fresh subprocesses (JAX fixes its devices when it starts): on
``--platform cpu`` with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (N host devices
that share the machine's cores, so no speedup is expected there: that run checks the code path
and that the results do not change), on ``--platform gpu`` with ``CUDA_VISIBLE_DEVICES`` cut
to the first N GPUs (of those already visible, or 0..N-1).
An :class:`~baxter_jax.Evaluator` then splits every chunk over the N devices by itself.

Rows (``kind``):

- ``energy``: ``Evaluator.evaluate`` end to end (as :mod:`baxter_jax.studies.bench` times it: input
  checks, copies, every chunk; best of the calls after the first), at every ``--batches`` size
  (strong scaling: same batch on every device count) and at ``--weak-batch`` x N (weak scaling);
- ``value_and_grad``: ``Evaluator.energy_and_grad`` at every ``--grad-batches`` size;
- ``ga``: :func:`baxter_jax.studies.optimization.optimize` ``("ga", "paper", seed=0)`` with the study's GA
  settings at population ``--ga-population`` for ``--ga-generations`` generations, in float64;
  ``first_call_s`` is the first run (compiles), ``wall_s`` a second, identical run; the best
  energy and point must be the same on every device count.

Efficiency = throughput(N) / (N * throughput(1)), for strong scaling at each batch and for weak
scaling (batch proportional to N). Chunk sizes count whole chunks (all devices together), as in
``Evaluator``; ``--per-device-chunks`` multiplies them (or the device's defaults) by N, which is
what a multi-GPU host wants to keep each GPU as busy as one GPU alone. The record goes to
``<out-dir>/scaling-<device>-<date>.json`` (device names, versions, command, rows, summary) and
with ``--plot`` a PNG of the same name.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time
import warnings

HERE = pathlib.Path(__file__).resolve().parent
KINDS = ("energy", "value_and_grad")


def _ints(text: str) -> list[int]:
    values = [int(float(v)) for v in text.split(",") if v.strip()]
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers like 1000,4000; got {text!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--platform", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument("--devices", type=_ints, default=[1, 2, 4], help="device counts")
    parser.add_argument("--batches", type=_ints, default=[1000, 4000, 16000])
    parser.add_argument("--grad-batches", type=_ints, default=[1000, 4000])
    parser.add_argument("--weak-batch", type=int, default=2000, help="energy rows per device")
    parser.add_argument("--ga-population", type=int, default=2000)
    parser.add_argument("--ga-generations", type=int, default=3, help="0: no GA rows")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--backend", default="rnea")
    parser.add_argument("--chunk-size", type=int)
    parser.add_argument("--grad-chunk-size", type=int)
    parser.add_argument("--per-device-chunks", action="store_true")
    parser.add_argument("--out-dir", type=pathlib.Path, default=HERE / "results")
    parser.add_argument("--plot", action="store_true", help="also write the scaling plot (PNG)")
    parser.add_argument(
        "--replot", type=pathlib.Path, help="only redraw the PNG of a recorded JSON file"
    )
    parser.add_argument("--worker", choices=("throughput", "ga"), help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", type=pathlib.Path, help=argparse.SUPPRESS)
    return parser


# ---- worker side: one device count, JAX started with those devices ---------------------------


def _evaluator(args: argparse.Namespace, dtype: str):
    import jax

    from baxter_jax import Evaluator
    from baxter_jax.energy import default_chunk_size

    scale = len(jax.devices()) if args.per_device_chunks else 1
    chunk = args.chunk_size or default_chunk_size(args.backend)
    grad_chunk = args.grad_chunk_size or default_chunk_size(args.backend, gradient=True)
    return Evaluator(
        backend=args.backend,
        dtype=dtype,
        chunk_size=chunk * scale,
        grad_chunk_size=grad_chunk * scale,
    )


def _throughput_rows(args: argparse.Namespace) -> list[dict]:
    import jax

    from baxter_jax.studies.bench import _random_batch, _timed

    n = len(jax.devices())
    ev = _evaluator(args, args.dtype)
    energy_batches = sorted({*args.batches, args.weak_batch * n})
    rows = []
    for kind, batches, fn, chunk in (
        ("energy", energy_batches, ev.evaluate, ev.chunk_size),
        ("value_and_grad", args.grad_batches, ev.energy_and_grad, ev.grad_chunk_size),
    ):
        for batch in batches:
            B, C = _random_batch(batch)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                first, best = _timed(fn, B, C)
            rows.append(
                {
                    "devices": n,
                    "kind": kind,
                    "batch": batch,
                    "trajectories_per_s": batch / best,
                    "wall_s": best,
                    "first_call_s": first,
                    "chunk_size": chunk,
                    "dtype": args.dtype,
                    "backend": args.backend,
                }
            )
            print(
                f"{n} devices {kind:>14} batch {batch:>8}: {batch / best:10.4g} traj/s", flush=True
            )
    return rows


def _ga_rows(args: argparse.Namespace) -> list[dict]:
    import jax

    from baxter_jax.studies.optimization import optimize

    n = len(jax.devices())
    ev = _evaluator(args, "float64")
    budget = args.ga_population * (args.ga_generations + 1)
    runs = [
        optimize(
            "ga",
            "paper",
            seed=0,
            budget=budget,
            options={"population_size": args.ga_population},
            evaluator=ev,
            progress=False,
        )
        for _ in range(2)  # the first compiles; the second reuses its compiled steps
    ]
    first, best = runs
    if (first["B"], first["C"]) != (best["B"], best["C"]):
        raise RuntimeError("two GA runs with seed 0 disagree: the run is not deterministic")
    print(
        f"{n} devices GA population {args.ga_population}: best {best['best_energy_J']:.12g} J "
        f"in {best['wall_s']:.2f} s (first run {first['wall_s']:.2f} s)",
        flush=True,
    )
    return [
        {
            "devices": n,
            "kind": "ga",
            "batch": args.ga_population,
            "trajectories_per_s": best["evaluations"] / best["wall_s"],
            "wall_s": best["wall_s"],
            "first_call_s": first["wall_s"],
            "chunk_size": ev.chunk_size,
            "dtype": "float64",
            "backend": args.backend,
            "generations": best["steps"],
            "evaluations": best["evaluations"],
            "best_energy_J": best["best_energy_J"],
            "B": best["B"],
            "C": best["C"],
        }
    ]


def _worker(args: argparse.Namespace) -> None:
    import jax

    if args.worker == "ga" or args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from baxter_jax.util.info import run_info

    rows = _throughput_rows(args) if args.worker == "throughput" else _ga_rows(args)
    info = run_info()
    info["device"]["devices"] = [str(d) for d in jax.devices()]
    args.worker_out.write_text(json.dumps({"run_info": info, "rows": rows}))


# ---- driver side: one subprocess per device count and part -----------------------------------


def _env(platform: str, n: int) -> dict[str, str]:
    env = dict(os.environ)
    if platform == "cpu":
        flags = [
            f
            for f in env.get("XLA_FLAGS", "").split()
            if not f.startswith("--xla_force_host_platform_device_count")
        ]
        env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={n}"])
        env["JAX_PLATFORMS"] = "cpu"
    else:  # the first n of the GPUs this process may use
        visible = env.get("CUDA_VISIBLE_DEVICES", "")
        ids = [i for i in visible.split(",") if i.strip()] or [str(i) for i in range(n)]
        if len(ids) < n:
            raise ValueError(f"{n} GPUs asked for, CUDA_VISIBLE_DEVICES={visible!r} allows {ids}")
        env["CUDA_VISIBLE_DEVICES"] = ",".join(ids[:n])
    return env


def _run_worker(args: argparse.Namespace, argv: list[str], part: str, n: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "rows.json"
        cmd = [sys.executable, __file__, *argv, "--worker", part, "--worker-out", str(out)]
        subprocess.run(cmd, env=_env(args.platform, n), check=True)
        record = json.loads(out.read_text())
    found = record["run_info"]["device"]["device_count"]
    if found != n:
        raise RuntimeError(f"asked for {n} {args.platform} devices, the worker saw {found}")
    return record


def _efficiency(rows: list[dict], kind: str, pairs: list[tuple[int, int]]) -> list[dict]:
    """throughput(n) / (n / n0 * throughput(n0)) along (devices, batch) pairs, n0 the first."""
    rate = {(r["devices"], r["batch"]): r["trajectories_per_s"] for r in rows if r["kind"] == kind}
    (n0, b0), out = pairs[0], []
    for n, b in pairs:
        if (n, b) in rate and (n0, b0) in rate:
            eff = rate[(n, b)] / (n / n0 * rate[(n0, b0)])
            out.append({"kind": kind, "devices": n, "batch": b, "efficiency": eff})
    return out


def _summary(args: argparse.Namespace, rows: list[dict]) -> dict:
    devices = sorted(args.devices)
    strong = [
        e
        for kind, batches in (("energy", args.batches), ("value_and_grad", args.grad_batches))
        for b in batches
        for e in _efficiency(rows, kind, [(n, b) for n in devices])
    ]
    weak = _efficiency(rows, "energy", [(n, args.weak_batch * n) for n in devices])
    ga = [r for r in rows if r["kind"] == "ga"]
    summary = {"strong": strong, "weak": weak}
    if ga:
        summary["ga_identical_across_devices"] = all(
            (r["best_energy_J"], r["B"], r["C"]) == (ga[0]["best_energy_J"], ga[0]["B"], ga[0]["C"])
            for r in ga
        )
        summary["ga_best_energy_J"] = sorted({r["best_energy_J"] for r in ga})
    return summary


def _plot(path: pathlib.Path, args: argparse.Namespace, rows: list[dict], summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    fig, (ax_rate, ax_eff) = plt.subplots(1, 2, figsize=(12, 5))
    series = [(k, b) for k, bs in zip(KINDS, (args.batches, args.grad_batches)) for b in bs]
    series += [("ga", args.ga_population)] if any(r["kind"] == "ga" for r in rows) else []
    style = {"energy": "-o", "value_and_grad": "--s", "ga": ":^"}
    strong = {(e["kind"], e["batch"]) for e in summary["strong"]}
    for i, (kind, batch) in enumerate(series):
        color = plt.cm.tab10.colors[i % 10]
        points = sorted(
            (r["devices"], r["trajectories_per_s"])
            for r in rows
            if r["kind"] == kind and r["batch"] == batch
        )
        size = "population" if kind == "ga" else "batch"
        label = f"{kind}, {size} {batch}"
        ax_rate.plot(*zip(*points), style[kind], color=color, label=label)
        if (kind, batch) in strong:
            eff = [
                (e["devices"], e["efficiency"])
                for e in summary["strong"]
                if (e["kind"], e["batch"]) == (kind, batch)
            ]
            ax_eff.plot(*zip(*eff), style[kind], color=color, label=f"strong: {label}")
    weak = [(e["devices"], e["efficiency"]) for e in summary["weak"]]
    if weak:
        label = f"weak: energy, {args.weak_batch} per device"
        ax_eff.plot(*zip(*weak), "-.D", color="black", label=label)
    ax_eff.axhline(1.0, color="gray", linewidth=1, linestyle=":")
    top = max([1.0] + [e["efficiency"] for e in summary["strong"] + summary["weak"]])
    ax_eff.set_ylim(0, 1.1 * top)
    ax_rate.set(yscale="log", ylabel="trajectories / s (GA: evaluations / s)")
    ax_rate.set_title("throughput; strong scaling: same batch on every device count")
    ax_eff.set(ylabel="efficiency = rate(N) / (N rate(1))")
    ax_eff.set_title("scaling efficiency")
    devices = sorted(args.devices)
    for ax in (ax_rate, ax_eff):
        ax.set_xscale("log")
        ax.set_xticks(devices, [str(n) for n in devices])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("devices")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{path.stem} ({args.platform}, {args.backend}, {args.dtype})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    if args.worker:
        _worker(args)
        return
    if args.replot:
        record = json.loads(args.replot.read_text())
        settings = argparse.Namespace(**record["settings"])
        _plot(args.replot.with_suffix(".png"), settings, record["rows"], record["summary"])
        print(f"wrote {args.replot.with_suffix('.png')}")
        return
    from baxter_jax.util.info import versions  # not run_info: JAX must not claim the GPUs here

    t0 = time.perf_counter()
    load_start = os.getloadavg()
    started = datetime.datetime.now(datetime.UTC)
    workers, rows = {}, []
    parts = ["throughput"] + (["ga"] if args.ga_generations > 0 else [])
    for n in sorted(args.devices):
        for part in parts:
            record = _run_worker(args, argv, part, n)
            workers[f"{n}-{part}"] = record["run_info"]
            rows += record["rows"]
    device = workers[next(iter(workers))]["device"]["device_kind"]
    slug = re.sub(r"[^A-Za-z0-9]+", "-", str(device)).strip("-").lower()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    path = args.out_dir / f"scaling-{slug}-{started:%Y%m%dT%H%M%S}.json"
    summary = _summary(args, rows)
    record = {
        "date_utc": started.isoformat(timespec="seconds"),
        "command": " ".join([pathlib.Path(sys.executable).name, *sys.argv]),
        "platform": args.platform,
        "versions": versions(),
        "settings": {
            k: str(v) if isinstance(v, pathlib.Path) else v
            for k, v in vars(args).items()
            if not k.startswith("worker")
        },
        "total_wall_s": time.perf_counter() - t0,
        # other work on the machine competes for the cores: 1, 5 and 15 min averages at start, end
        "load_average": {"start": load_start, "end": os.getloadavg()},
        "workers": workers,
        "rows": rows,
        "summary": summary,
    }
    path.write_text(json.dumps(record, indent=1))
    for e in summary["strong"] + summary["weak"]:
        print(
            f"efficiency {e['kind']:>14} batch {e['batch']:>8} on {e['devices']} devices: {e['efficiency']:.3f}"
        )
    if "ga_identical_across_devices" in summary:
        print(f"GA best identical across device counts: {summary['ga_identical_across_devices']}")
    print(f"wrote {path}")
    if args.plot:
        png = path.with_suffix(".png")
        _plot(png, args, rows, summary)
        print(f"wrote {png}")
    if not summary.get("ga_identical_across_devices", True):
        sys.exit(
            f"the GA's best point differs between device counts: {summary['ga_best_energy_J']}"
        )


if __name__ == "__main__":
    main()
