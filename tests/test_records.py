"""The recorded benchmark results are what the docs cite: each must be readable strict JSON."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def _strict(text: str) -> None:
    def no_constant(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    json.loads(text, parse_constant=no_constant)


def test_every_record_is_strict_json():
    records = sorted(RESULTS.rglob("*.json"))
    assert len(records) > 10
    bad = []
    for path in records:
        try:
            _strict(path.read_text())
        except ValueError as error:
            bad.append(f"{path.relative_to(RESULTS)}: {error}")
    assert not bad, "\n".join(bad)
