"""`baxter-jax model`: print, write or check the generated MJCF."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the command."""
    mod = subparsers.add_parser("model", help="print, write or check the MJCF model")
    mod.add_argument(
        "--write",
        action="store_true",
        help="regenerate assets/baxter_arm.xml and assets/baxter_scene.xml",
    )
    mod.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if a generated asset differs from what its generator writes",
    )
    mod.set_defaults(handler=run)
    return mod


def run(args: argparse.Namespace) -> int:
    """Print the arm's MJCF, or write / check both generated assets (arm and scene)."""
    from baxter_jax.physics import model, scene

    assets = (
        (model.ASSET_PATH, model.mjcf_xml, model.write_asset),
        (scene.ASSET_PATH, scene.scene_xml, scene.write_asset),
    )
    if args.write:
        for _, _, write in assets:
            print(write())
        if not args.check:
            return 0
    if args.check:  # after --write too: the check then confirms what was written
        status = 0
        for path, generate, _ in assets:
            same = Path(path).exists() and Path(path).read_text() == generate()
            verdict = (
                "up to date"
                if same
                else "DIFFERS from the generator (run: baxter-jax model --write)"
            )
            print(f"{path}: {verdict}")
            status |= 0 if same else 1
        return status
    sys.stdout.write(model.mjcf_xml())
    return 0
