"""`ghap-jax demo [--out DIR] [--count N] [--views V]`: build a procedural scene, reduce it
to 10 %, write both and (optionally) full | reduced renders with their PSNR."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ghap_jax.cli._common import EXIT_OK, positive_int, progress_bar, write_scene


def add_parser(subparsers) -> None:
    """Register `demo`."""
    parser = subparsers.add_parser("demo", help="build a procedural scene, reduce it, "
                                   "write both")
    parser.add_argument("--out", default="ghap_demo", help="folder for full.ply, reduced.ply")
    parser.add_argument("--count", type=positive_int, default=200_000)
    parser.add_argument("--views", type=int, default=4,
                        help="orbit views rendered before/after (0: none)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Build, reduce (timing a compiled second run), write, render."""
    from ghap_jax.demo import procedural_scene
    from ghap_jax.reduce import ReduceConfig, reduce

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = procedural_scene(args.count, seed=0)
    print(f"built a procedural scene of {scene.count:,} Gaussians "
          f"(torus, sphere, ground) in {time.perf_counter() - t0:.2f} s")
    config = ReduceConfig()
    with progress_bar("block") as progress:
        reduced, info = reduce(scene, ratio=0.1, config=config, progress=progress)
    seconds = info.seconds
    print(f"reduced to {info.output_count:,} Gaussians (10%) with GHAP: "
          f"{info.num_blocks} KD-tree blocks of <= {info.block_size}, "
          f"{info.iterations_mean:.1f} iterations per block on average, "
          f"{info.reseeded} empty clusters re-seeded")
    print(f"time: {seconds['total']:.2f} s including compilation "
          f"(partition {seconds['partition']:.2f} s, solve {seconds['solve']:.2f} s, "
          f"assemble {seconds['assemble']:.2f} s)")
    _, again = reduce(scene, ratio=0.1, config=config)
    print(f"a second, compiled run takes {again.seconds['total']:.2f} s")
    write_scene(scene, out / "full.ply")
    write_scene(reduced, out / "reduced.ply")
    print(f"wrote {out / 'full.ply'} and {out / 'reduced.ply'} "
          f"({(out / 'reduced.ply').stat().st_size / 2**20:.1f} MiB vs "
          f"{(out / 'full.ply').stat().st_size / 2**20:.1f} MiB)")
    if args.views:
        _demo_renders(scene, reduced, out, args.views)
    return EXIT_OK


def _demo_renders(full, reduced, out: Path, views: int) -> None:
    """Render both scenes from orbit cameras; write full | reduced PNGs and print PSNR."""
    import numpy as np

    from ghap_jax import splat
    from ghap_jax.cameras import orbit_cameras
    from ghap_jax.io.png import write_png
    from ghap_jax.metrics import psnr

    t0 = time.perf_counter()
    rig = orbit_cameras(full, views, 256, 256, seed=0)
    # One capacity per scene for all views, so each scene compiles its renderer once.
    caps = [splat.estimate_capacity(s, rig.cameras) for s in (full, reduced)]
    scores = []
    for name, camera in zip(rig.names, rig.cameras):
        before = np.asarray(splat.render(full, camera, capacity=caps[0]).image)
        after = np.asarray(splat.render(reduced, camera, capacity=caps[1]).image)
        scores.append(float(psnr(after, before)))
        write_png(out / f"{name}_full_vs_reduced.png", np.concatenate([before, after], axis=1))
    print(f"rendered {views} orbit views at 256x256 in {time.perf_counter() - t0:.1f} s: "
          f"PSNR of the 10% scene against the full one {np.mean(scores):.2f} dB "
          f"(black background, no fine-tuning; full | reduced side by side in {out})")
