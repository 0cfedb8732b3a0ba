"""Throughput vs batch size of the records in benchmarks/results/ (PNG).

python benchmarks/plot.py [results-dir | record.json ...] [--out benchmarks/throughput.png]

With record files, only those are drawn (e.g. one run per device with the current defaults); with
a folder, every `throughput-*.json` in it (the best rate per batch over its records).
"""

import argparse
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def main() -> None:
    here = pathlib.Path(__file__).parent
    parser = argparse.ArgumentParser()
    parser.add_argument("paths", nargs="*", default=[here / "results"])
    parser.add_argument("--out", default=here / "throughput.png")
    args = parser.parse_args()
    series: dict[tuple, list[tuple[int, float]]] = {}
    baselines: dict[str, float] = {}
    paths = [pathlib.Path(p) for p in args.paths]
    files = [f for p in paths for f in (sorted(p.glob("throughput-*.json")) if p.is_dir() else [p])]
    for path in files:
        record = json.loads(path.read_text())
        device = record["device"]["device_kind"]
        for row in record["rows"]:
            if row["backend"] == "c-mujoco-loop":
                baselines[device] = max(baselines.get(device, 0.0), row["trajectories_per_s"])
                continue
            kind = row.get("kind", "energy") + (
                f" {row['grad_mode']}" if row.get("grad_mode") else ""
            )
            key = (device, row["backend"], kind, row["dtype"])
            series.setdefault(key, []).append((row["batch"], row["trajectories_per_s"]))
    fig, ax = plt.subplots(figsize=(12, 6))
    colors = plt.cm.tab20.colors
    for i, ((device, backend, kind, dtype), points) in enumerate(sorted(series.items())):
        best: dict[int, float] = {}
        for batch, rate in points:  # best over chunk sizes and repeated records
            best[batch] = max(best.get(batch, 0.0), rate)
        xs = sorted(best)
        style = "-" if kind == "energy" else "--"
        ax.plot(
            xs,
            [best[x] for x in xs],
            style,
            marker="o",
            color=colors[i % len(colors)],
            label=f"{backend} {kind} {dtype} ({device})",
        )
    for i, (device, rate) in enumerate(sorted(baselines.items())):
        ax.axhline(rate, color="gray", linestyle=":", linewidth=1)
        ax.text(
            1,
            rate * (1.1 if i % 2 else 0.7),
            f"C MuJoCo mj_inverse loop, one core ({device})",
            fontsize=7,
            color="gray",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("candidates per call")
    ax.set_ylabel("trajectories / s (1201 samples each)")
    ax.set_title("Batched energy evaluation throughput")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(args.out)


if __name__ == "__main__":
    main()
