"""Print the markdown table of every record in benchmarks/results/ (pasted into benchmarks/README.md).

python benchmarks/table.py [results-dir]
"""

import json
import pathlib
import sys


def main() -> None:
    folder = pathlib.Path(
        sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent / "results"
    )
    print(
        "| device | backend | kind | dtype | batch | chunk | trajectories/s | points/s | peak device GB | record |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in sorted(folder.glob("throughput-*.json")):
        record = json.loads(path.read_text())
        device = record["device"]["device_kind"]
        for row in record["rows"]:
            peak = row.get("peak_device_bytes")
            kind = row.get("kind", "energy")
            if row.get("grad_mode"):
                kind += f" ({row['grad_mode']})"
            print(
                f"| {device} | {row['backend']} | {kind} | {row['dtype']} | {row['batch']} | "
                f"{row.get('chunk_size', '')} | {row['trajectories_per_s']:.3g} | {row['points_per_s']:.3g} | "
                f"{'' if peak is None else f'{peak / 1e9:.2f}'} | {path.name} |"
            )


if __name__ == "__main__":
    main()
