"""`baxter-jax model`: print, write or check the generated MJCF."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the command."""
    mod = subparsers.add_parser("model", help="print, write or check the MJCF model")
    mod.add_argument("--write", action="store_true", help="regenerate assets/baxter_arm.xml")
    mod.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if assets/baxter_arm.xml differs from what the generator writes",
    )
    mod.set_defaults(handler=run)
    return mod


def run(args: argparse.Namespace) -> int:
    from baxter_jax.physics.model import ASSET_PATH, mjcf_xml, write_asset

    if args.write:
        print(write_asset())
        if not args.check:
            return 0
    if args.check:  # after --write too: the check then confirms what was written
        asset = Path(ASSET_PATH)
        same = asset.exists() and asset.read_text() == mjcf_xml()
        print(
            f"{ASSET_PATH}: {'up to date' if same else 'DIFFERS from the generator (run: baxter-jax model --write)'}"
        )
        return 0 if same else 1
    sys.stdout.write(mjcf_xml())
    return 0
