"""`ghap-jax`: the command line. The only module that prints or exits.

Exit codes: 0 success; 1 a data problem (missing, unreadable or invalid scene file);
2 a usage problem (bad arguments, a request the scene cannot meet, an output path that
exists or is the input); 130 interrupted. Errors are one line on stderr; output files
are written atomically, so a failed or interrupted run leaves none behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

EXIT_OK, EXIT_DATA, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """A problem with the command line (exit code 2)."""


def _enable_compilation_cache() -> None:
    """Persist XLA compilations across runs (GHAP_JAX_CACHE=off disables; =DIR moves it)."""
    import jax

    where = os.environ.get("GHAP_JAX_CACHE", "")
    if where.lower() == "off":
        return
    cache = Path(where) if where else Path.home() / ".cache" / "ghap_jax" / "xla"
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home just means no cache
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def _reduce_with_progress(scene, config, **amount):
    """`ghap_jax.reduce` with a block progress bar on stderr when it is a terminal."""
    from tqdm import tqdm

    from ghap_jax.reduce import reduce

    with tqdm(total=0, desc="reducing", unit="block", disable=not sys.stderr.isatty(),
              leave=False, file=sys.stderr) as bar:
        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        return reduce(scene, config=config, progress=progress, **amount)


def _scene_summary(scene, path: Path) -> dict:
    import numpy as np

    means = np.asarray(scene.means)
    alpha = 1.0 / (1.0 + np.exp(-np.asarray(scene.opacity_logits, np.float64)))
    scales = np.exp(np.asarray(scene.log_scales, np.float64))
    return {
        "path": str(path),
        "count": scene.count,
        "sh_degree": scene.sh_degree,
        "extras": sorted(scene.extras),
        "bbox_min": means.min(0).round(6).tolist(),
        "bbox_max": means.max(0).round(6).tolist(),
        "opacity_mean": round(float(alpha.mean()), 6),
        "scale_median": np.median(scales, 0).round(8).tolist(),
        "file_bytes": path.stat().st_size,
    }


def _read(path: str, on_invalid: str = "error"):
    from ghap_jax.io import load_scene

    scene, dropped = load_scene(path, on_invalid=on_invalid)
    if dropped:
        print(f"ghap-jax: {path}: dropped {dropped:,} Gaussians with NaN/Inf or degenerate "
              "values (--on-invalid drop)", file=sys.stderr)
    return scene


def cmd_info(args: argparse.Namespace) -> int:
    scene = _read(args.scene)
    summary = _scene_summary(scene, Path(args.scene))
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:>14}: {value}")
    return EXIT_OK


def _check_output(inp: Path, out: Path, force: bool) -> None:
    from ghap_jax.io import WRITERS

    if out.suffix.lower() not in WRITERS:
        raise UsageError(f"{out}: output must be one of {', '.join(WRITERS)}")
    if not out.parent.is_dir():
        raise UsageError(f"{out}: folder {out.parent} does not exist")
    if out.exists():
        if inp.exists() and out.resolve() == inp.resolve():
            raise UsageError(f"{out}: refusing to overwrite the input scene")
        if not force:
            raise UsageError(f"{out}: exists (pass --force to replace it)")


def _reduce_config(args: argparse.Namespace):
    from ghap_jax.partition import PartitionConfig
    from ghap_jax.reduce import ReduceConfig

    base = ReduceConfig.reference() if args.preset == "reference" else ReduceConfig()
    gmr = base.gmr
    gmr_changes = {k: v for k, v in (("cost", args.cost), ("max_iters", args.max_iters),
                                     ("rtol", args.tol), ("atol", args.atol),
                                     ("covariance_update", args.covariance)) if v is not None}
    part = base.partition
    if args.depth is not None:
        part = PartitionConfig(depth=args.depth, axis=args.axis or part.axis)
    elif args.block_size is not None:
        part = PartitionConfig(block_size=args.block_size, axis=args.axis or part.axis)
    elif args.axis is not None:
        part = dataclasses.replace(part, axis=args.axis)
    changes = {}
    if args.appearance is not None:
        blend = args.appearance == "blend"
        changes.update(colour="blend" if blend else "nearest",
                       opacity="union" if blend else "nearest")
    if args.seed is not None:
        changes["seed"] = args.seed
    try:
        return dataclasses.replace(base, gmr=dataclasses.replace(gmr, **gmr_changes),
                                   partition=part, **changes)
    except ValueError as err:
        raise UsageError(str(err)) from None


def cmd_reduce(args: argparse.Namespace) -> int:
    from ghap_jax.io import write_scene
    from ghap_jax.reduce import target_count

    inp, out = Path(args.input), Path(args.output)
    if args.ratio is not None and not 0.0 < args.ratio < 1.0:
        raise UsageError(f"ratio must be strictly between 0 and 1, got {args.ratio}")
    if args.count is not None and args.count < 1:
        raise UsageError(f"count must be at least 1, got {args.count}")
    _check_output(inp, out, args.force)
    config = _reduce_config(args)
    t0 = time.perf_counter()
    scene = _read(args.input, args.on_invalid)
    t_read = time.perf_counter() - t0
    try:
        count = target_count(scene.count, args.ratio, args.count)
    except ValueError as err:
        raise UsageError(f"{inp}: {err}") from None
    reduced, info = _reduce_with_progress(scene, config, count=count)
    t1 = time.perf_counter()
    write_scene(reduced, out)
    t_write = time.perf_counter() - t1
    report = {
        "input": str(inp), "output": str(out),
        "input_count": info.input_count, "output_count": info.output_count,
        "seconds": round(time.perf_counter() - t0, 4),
        "reduce_seconds": {k: round(v, 4) for k, v in info.seconds.items()},
        "read_seconds": round(t_read, 4), "write_seconds": round(t_write, 4),
        "iterations_mean": round(info.iterations_mean, 3),
        "iterations_max": info.iterations_max,
        "objective": info.objective, "reseeded": info.reseeded,
        "unconverged_blocks": info.unconverged_blocks,
        "depth": info.depth, "blocks": info.num_blocks, "block_size": info.block_size,
        "cost": config.gmr.cost, "covariance": config.gmr.covariance_update,
        "colour": config.colour, "opacity": config.opacity,
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{inp} -> {out}: {info.input_count:,} -> {info.output_count:,} Gaussians "
              f"in {report['seconds']:.2f} s ({config.gmr.cost} cost, {info.num_blocks} blocks "
              f"of <= {info.block_size}, {info.iterations_mean:.1f} iterations per block, "
              f"{info.reseeded} re-seeded)")
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from ghap_jax.demo import procedural_scene
    from ghap_jax.io import write_scene
    from ghap_jax.reduce import ReduceConfig, reduce

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = procedural_scene(args.count, seed=0)
    print(f"built a procedural scene of {scene.count:,} Gaussians "
          f"(torus, sphere, ground) in {time.perf_counter() - t0:.2f} s")
    config = ReduceConfig()
    reduced, info = _reduce_with_progress(scene, config, ratio=0.1)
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
    from ghap_jax.render_cli import write_png

    t0 = time.perf_counter()
    rig = orbit_cameras(full, views, 256, 256, seed=0)
    # One capacity per scene for all views, so each scene compiles its renderer once.
    caps = [splat.estimate_capacity(s, rig.cameras) for s in (full, reduced)]
    scores = []
    for name, camera in zip(rig.names, rig.cameras):
        before = np.asarray(splat.render(full, camera, capacity=caps[0]).image)
        after = np.asarray(splat.render(reduced, camera, capacity=caps[1]).image)
        mse = float(np.mean((before - after) ** 2))
        scores.append(10.0 * np.log10(1.0 / max(mse, 1e-12)))
        write_png(out / f"{name}_full_vs_reduced.png", np.concatenate([before, after], axis=1))
    print(f"rendered {views} orbit views at 256x256 in {time.perf_counter() - t0:.1f} s: "
          f"PSNR of the 10% scene against the full one {np.mean(scores):.2f} dB "
          f"(black background, no fine-tuning; full | reduced side by side in {out})")


def cmd_convert(args: argparse.Namespace) -> int:
    from ghap_jax.io import write_scene

    inp, out = Path(args.input), Path(args.output)
    _check_output(inp, out, args.force)
    scene = _read(args.input, args.on_invalid)
    write_scene(scene, out)
    print(f"{inp} -> {out}: {scene.count:,} Gaussians, SH degree {scene.sh_degree}")
    return EXIT_OK


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit code 2, as documented
        raise UsageError(f"{self.prog}: {message}")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _add_on_invalid(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--on-invalid", choices=["error", "drop"], default="error",
                        help="Gaussians with NaN/Inf values or zero rotations: fail (default) "
                             "or drop them and say how many")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ghap-jax", description="Compact 3D Gaussian Splatting scenes with "
                     "GHAP (optimal-transport Gaussian mixture reduction).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    info = sub.add_parser("info", help="describe a scene file")
    info.add_argument("scene")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=cmd_info)

    red = sub.add_parser("reduce", help="reduce a scene to fewer Gaussians")
    red.add_argument("input")
    red.add_argument("output", help="output .ply (never the input; see --force)")
    amount = red.add_mutually_exclusive_group(required=True)
    amount.add_argument("--ratio", type=float, help="fraction to keep, in (0, 1)")
    amount.add_argument("--count", type=int, help="exact number of Gaussians to keep")
    red.add_argument("--cost", choices=["frobenius", "kl"], default=None)
    tree = red.add_mutually_exclusive_group()
    tree.add_argument("--depth", type=int, help="KD-tree depth (2^D blocks)")
    tree.add_argument("--block-size", type=_positive_int,
                      help="largest block wanted; the depth follows (default 256)")
    red.add_argument("--axis", choices=["cycle", "widest"], default=None)
    red.add_argument("--max-iters", type=_positive_int, default=None)
    red.add_argument("--tol", type=float, default=None,
                     help="relative objective change that stops a block (default 1e-4)")
    red.add_argument("--atol", type=float, default=None, help="absolute tolerance")
    red.add_argument("--seed", type=int, default=None)
    red.add_argument("--appearance", choices=["nearest", "blend"], default=None,
                     help="blend (default): opacity-weighted colour, opacity "
                          "1 - prod(1 - alpha); nearest: copy the donor's (the reference)")
    red.add_argument("--covariance", choices=["auto", "mean", "moment"], default=None,
                     help="merged covariance: moment (default; covers the members), mean "
                          "(the released code's), auto (the cost's exact barycentre)")
    red.add_argument("--preset", choices=["default", "reference"], default="default",
                     help="reference: the released code's recipe (depth 10, atol 1e-5, "
                          "mean covariance, nearest-donor appearance)")
    red.add_argument("--force", action="store_true", help="replace an existing output")
    red.add_argument("--json", action="store_true", help="print one JSON object")
    _add_on_invalid(red)
    red.set_defaults(run=cmd_reduce)

    conv = sub.add_parser("convert", help="convert between .ply, .splat and .spz")
    conv.add_argument("input")
    conv.add_argument("output", help="output file; the format follows its extension")
    conv.add_argument("--force", action="store_true", help="replace an existing output")
    _add_on_invalid(conv)
    conv.set_defaults(run=cmd_convert)

    demo = sub.add_parser("demo", help="build a procedural scene, reduce it, write both")
    demo.add_argument("--out", default="ghap_demo", help="folder for full.ply, reduced.ply")
    demo.add_argument("--count", type=_positive_int, default=200_000)
    demo.add_argument("--views", type=int, default=4,
                      help="orbit views rendered before/after (0: none)")
    demo.set_defaults(run=cmd_demo)

    from ghap_jax.render_cli import add_render_arguments, run_render

    ren = sub.add_parser("render", help="render a scene to PNG images")
    add_render_arguments(ren)
    ren.set_defaults(run=run_render)
    return parser


def _guarded(run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    from ghap_jax.io import SceneFormatError

    try:
        return run(args)
    except UsageError as err:
        print(f"ghap-jax: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except SceneFormatError as err:
        print(f"ghap-jax: error: {err}", file=sys.stderr)
        return EXIT_DATA
    except KeyboardInterrupt:
        print("ghap-jax: interrupted; no output written", file=sys.stderr)
        return EXIT_INTERRUPTED


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except UsageError as err:
        print(f"ghap-jax: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    _enable_compilation_cache()
    return _guarded(args.run, args)


if __name__ == "__main__":
    sys.exit(main())
