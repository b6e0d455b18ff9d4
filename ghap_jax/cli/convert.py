"""`ghap-jax convert IN OUT`: between .ply, .splat and .spz (the format follows OUT)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ghap_jax.cli._common import (
    EXIT_OK,
    add_force,
    add_on_invalid,
    check_output,
    read_scene,
    write_scene,
)


def add_parser(subparsers) -> None:
    """Register `convert`."""
    parser = subparsers.add_parser("convert", help="convert between .ply, .splat and .spz")
    parser.add_argument("input")
    parser.add_argument("output", help="output file; the format follows its extension")
    add_force(parser)
    add_on_invalid(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Read, write atomically, say what was converted."""
    inp, out = Path(args.input), Path(args.output)
    check_output(inp, out, args.force)
    scene = read_scene(args.input, args.on_invalid)
    write_scene(scene, out)
    print(f"{inp} -> {out}: {scene.count:,} Gaussians, SH degree {scene.sh_degree}")
    return EXIT_OK
