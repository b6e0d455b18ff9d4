"""`ghap-jax`: the command line. The only module that prints or exits.

Exit codes: 0 success; 1 a data problem (missing, unreadable or invalid scene file);
2 a usage problem (bad arguments, a request the scene cannot meet, an output path that
exists or is the input); 130 interrupted. Errors are one line on stderr; output files
are written atomically, so a failed or interrupted run leaves none behind. `reduce
--stream` (automatic for a .ply larger than 1/16 of memory) has the same codes, report
and output file as the in-memory path.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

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


@contextlib.contextmanager
def _progress_bar(unit: str) -> Iterator[Callable[[int, int], None]]:
    """A progress callback(done, total) drawing a bar on stderr when it is a terminal."""
    from tqdm import tqdm

    with tqdm(total=0, desc="reducing", unit=unit, disable=not sys.stderr.isatty(),
              leave=False, file=sys.stderr) as bar:
        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        yield progress


def _reduce_with_progress(scene, config, **amount):
    """`ghap_jax.reduce` (a ReduceConfig) or `ghap_jax.baselines.prune` (a BaselineConfig)
    with a progress bar (blocks, or significance views) on stderr when it is a terminal."""
    from ghap_jax.baselines import BaselineConfig, prune
    from ghap_jax.driver import reduce

    run, unit = (prune, "view") if isinstance(config, BaselineConfig) else (reduce, "block")
    with _progress_bar(unit) as progress:
        return run(scene, config=config, progress=progress, **amount)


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


def _report_dropped(path, dropped: int) -> None:
    if dropped:
        print(f"ghap-jax: {path}: dropped {dropped:,} Gaussians with NaN/Inf or degenerate "
              "values (--on-invalid drop)", file=sys.stderr)


def _read(path: str, on_invalid: str = "error"):
    from ghap_jax.io import load_scene

    scene, dropped = load_scene(path, on_invalid=on_invalid)
    _report_dropped(path, dropped)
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


GHAP_ONLY_OPTIONS = ("cost", "depth", "block_size", "axis", "max_iters", "tol", "atol",
                     "appearance", "covariance", "opacity", "weight", "frobenius_unit")
SIGNIFICANCE_OPTIONS = ("significance_views", "significance_resolution")


def _option(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _baseline_config(args: argparse.Namespace):
    """The BaselineConfig of --method random|opacity|opacity-volume|significance.

    GHAP's own options are rejected with a baseline (they would silently do nothing).
    """
    from ghap_jax.baselines import BaselineConfig

    method = args.method.replace("-", "_")
    given = [_option(d) for d in GHAP_ONLY_OPTIONS if getattr(args, d) is not None]
    if args.preset != "default":
        given.append("--preset")
    if given:
        raise UsageError(f"{', '.join(given)} only apply to --method ghap, not {args.method}")
    sizes = {k: v for k, v in (("views", args.significance_views),
                               ("resolution", args.significance_resolution)) if v is not None}
    return BaselineConfig(method=method, seed=args.seed or 0, **sizes)


def _reduce_config(args: argparse.Namespace):
    """ReduceConfig for --method ghap (the default); BaselineConfig for the baselines."""
    from ghap_jax.partition import PartitionConfig
    from ghap_jax.plan import ReduceConfig

    extra = [_option(d) for d in SIGNIFICANCE_OPTIONS if getattr(args, d) is not None]
    if extra and args.method != "significance":
        raise UsageError(f"{', '.join(extra)} only apply to --method significance")
    if args.method != "ghap":
        return _baseline_config(args)
    base = ReduceConfig.reference() if args.preset == "reference" else ReduceConfig()
    gmr = base.gmr
    gmr_changes = {k: v for k, v in (("cost", args.cost), ("max_iters", args.max_iters),
                                     ("rtol", args.tol), ("atol", args.atol),
                                     ("covariance_update", args.covariance),
                                     ("frobenius_unit", args.frobenius_unit)) if v is not None}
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
    if args.opacity is not None:
        changes["opacity"] = args.opacity
    if args.weight is not None:
        changes["weight"] = args.weight
    if args.seed is not None:
        changes["seed"] = args.seed
    try:
        return dataclasses.replace(base, gmr=dataclasses.replace(gmr, **gmr_changes),
                                   partition=part, **changes)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _check_amount(args: argparse.Namespace) -> None:
    if args.ratio is not None and not 0.0 < args.ratio < 1.0:
        raise UsageError(f"ratio must be strictly between 0 and 1, got {args.ratio}")
    if args.count is not None and args.count < 1:
        raise UsageError(f"count must be at least 1, got {args.count}")


def _reduce_scene(args: argparse.Namespace, scene, inp: Path, config):
    """Reduce `scene` by the parsed --ratio/--count with a progress bar: (scene, info)."""
    from ghap_jax.plan import target_count

    try:
        count = target_count(scene.count, args.ratio, args.count)
    except ValueError as err:
        raise UsageError(f"{inp}: {err}") from None
    return _reduce_with_progress(scene, config, count=count)


# Stream automatically (reduce_file) when the input .ply is larger than this fraction of
# the machine's memory: the in-memory path peaks at about 12x the file of an SH0 scene
# (3M Gaussians: 168 MB file, 2.0 GB peak RSS; benchmarks/RESULTS.md).
AUTO_STREAM_MEMORY_FRACTION = 1 / 16


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def _stream_wanted(args: argparse.Namespace, inp: Path, out: Path, config) -> bool:
    """--stream, --no-stream, or by default: a .ply to a .ply larger than
    AUTO_STREAM_MEMORY_FRACTION of physical memory (GHAP only; the result is the same)."""
    from ghap_jax.baselines import BaselineConfig

    if isinstance(config, BaselineConfig):
        if args.stream:
            raise UsageError(f"--stream applies to --method ghap only, not {args.method}")
        return False
    if args.stream is not None:
        return args.stream
    memory = _physical_memory()
    plys = inp.suffix.lower() == ".ply" and out.suffix.lower() == ".ply"
    return (plys and memory is not None and inp.is_file()
            and inp.stat().st_size > AUTO_STREAM_MEMORY_FRACTION * memory)


def _reduce_streamed(args: argparse.Namespace, inp: Path, out: Path, config):
    """`ghap_jax.stream.reduce_file` with a progress bar: its FileReduceInfo."""
    from ghap_jax.io import SceneFormatError
    from ghap_jax.driver import reduce_file

    with _progress_bar("block") as progress:
        try:
            result = reduce_file(inp, out, ratio=args.ratio, count=args.count, config=config,
                                 on_invalid=args.on_invalid, progress=progress)
        except SceneFormatError:
            raise
        except ValueError as err:  # a ratio or count the scene cannot meet
            raise UsageError(f"{inp}: {err}") from None
    _report_dropped(inp, result.dropped)
    return result


def cmd_reduce(args: argparse.Namespace) -> int:
    from ghap_jax.io import write_scene

    inp, out = Path(args.input), Path(args.output)
    _check_amount(args)
    _check_output(inp, out, args.force)
    config = _reduce_config(args)
    t0 = time.perf_counter()
    streamed = None
    if _stream_wanted(args, inp, out, config):
        result = _reduce_streamed(args, inp, out, config)
        info, streamed = result.reduce, result.streamed
        t_read, t_write = info.seconds["read"], info.seconds["write"]
        info = info._replace(seconds={k: v for k, v in info.seconds.items()
                                      if k not in ("read", "write")})
    else:
        scene = _read(args.input, args.on_invalid)
        t_read = time.perf_counter() - t0
        reduced, info = _reduce_scene(args, scene, inp, config)
        t1 = time.perf_counter()
        write_scene(reduced, out)
        t_write = time.perf_counter() - t1
    fields, words = _method_report(info, config)
    report = {
        "input": str(inp), "output": str(out),
        "input_count": info.input_count, "output_count": info.output_count,
        "seconds": round(time.perf_counter() - t0, 4),
        "reduce_seconds": {k: round(v, 4) for k, v in info.seconds.items()},
        "read_seconds": round(t_read, 4), "write_seconds": round(t_write, 4),
        "streamed": bool(streamed), **fields,
    }
    if streamed is not None and not streamed:
        words += "; read into memory: streaming needs a binary .ply in and out"
    elif streamed:
        words += "; streamed from the file"
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{inp} -> {out}: {info.input_count:,} -> {info.output_count:,} Gaussians "
              f"in {report['seconds']:.2f} s ({words})")
    return EXIT_OK


def _method_report(info, config) -> tuple[dict, str]:
    """(method-specific report fields, a few words on what was done) of a reduction."""
    from ghap_jax.baselines import BaselineConfig

    if isinstance(config, BaselineConfig):
        fields: dict = {"method": info.method, "seed": config.seed}
        words = {"random": f"random baseline: a uniform subset, seed {config.seed}",
                 "opacity": "opacity baseline: kept the most opaque",
                 "opacity_volume": "opacity-volume baseline: kept the largest opacity x volume",
                 "significance": "significance baseline: kept the highest LightGaussian "
                                 "global significance"}[info.method]
        if info.views:
            width, height = info.resolution
            fields.update(significance_views=info.views,
                          significance_resolution=[width, height])
            words += f" over {info.views} orbit views at {width}x{height}"
        return fields, words
    fields = {
        "method": "ghap",
        "iterations_mean": round(info.iterations_mean, 3),
        "iterations_max": info.iterations_max,
        "objective": info.objective, "reseeded": info.reseeded,
        "unconverged_blocks": info.unconverged_blocks,
        "depth": info.depth, "blocks": info.num_blocks, "block_size": info.block_size,
        "cost": config.gmr.cost, "covariance": config.gmr.covariance_update,
        "frobenius_unit": config.gmr.frobenius_unit,
        "colour": config.colour, "opacity": config.opacity, "weight": config.weight,
    }
    words = (f"{config.gmr.cost} cost, {info.num_blocks} blocks of <= {info.block_size}, "
             f"{info.iterations_mean:.1f} iterations per block, {info.reseeded} re-seeded")
    return fields, words


def cmd_demo(args: argparse.Namespace) -> int:
    from ghap_jax.demo import procedural_scene
    from ghap_jax.io import write_scene
    from ghap_jax.driver import reduce
    from ghap_jax.plan import ReduceConfig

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


# --------------------------------------------------------------------------- refine, compact, eval

DEFAULT_VIEWS = 48        # data-free teacher views for training
DEFAULT_HELDOUT = 12      # held-out views (never trained on)
DEFAULT_RESOLUTION = 256  # orbit image size (before --downscale)
DEFAULT_STEPS = 1000
COMPACT_STEPS = 300  # biker rho 0.1: +2.9 dB held-out after 100 steps (RESULTS_compact.md)


def _parse_rgb(text: str) -> tuple[float, float, float]:
    try:
        rgb = tuple(float(v) for v in text.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0.0 <= v <= 1.0 for v in rgb):
        raise argparse.ArgumentTypeError(f"expected R,G,B in [0, 1], got {text!r}")
    return rgb  # type: ignore[return-value]


def _add_view_options(p: argparse.ArgumentParser, *, training: bool, seed: bool = True) -> None:
    """Image size, background and held-out options shared by refine, compact and eval."""
    p.add_argument("--resolution", type=_positive_int, default=DEFAULT_RESOLUTION,
                   help=f"orbit image size in pixels before --downscale "
                        f"(default {DEFAULT_RESOLUTION})")
    p.add_argument("--downscale", type=_positive_int, default=1,
                   help="shrink images and cameras by this integer factor (default 1)")
    p.add_argument("--background", type=_parse_rgb, default=(0.0, 0.0, 0.0), metavar="R,G,B",
                   help="background composited behind scenes and transparent photos "
                        "(default 0,0,0; NeRF-synthetic uses 1,1,1)")
    if training:
        p.add_argument("--heldout", type=_positive_int, default=DEFAULT_HELDOUT,
                       help=f"held-out views scored before/after (default {DEFAULT_HELDOUT})")
        p.add_argument("--eval-every", type=int, default=0,
                       help="also score held-out views every K steps (default: only "
                            "before and after)")
        p.add_argument("--train-geometry", action="store_true",
                       help="also train means, scales and rotations (default: frozen)")
        if seed:
            p.add_argument("--seed", type=int, default=None, help="camera rig and order seed")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _split_dataset(path: Path) -> tuple[Path, Path | None]:
    """(training cameras file/folder, held-out file or None) of an image dataset."""
    if path.is_dir() and (path / "transforms_train.json").is_file():
        test = path / "transforms_test.json"
        return path / "transforms_train.json", (test if test.is_file() else None)
    if path.is_file() and path.name == "transforms_train.json":
        test = path.with_name("transforms_test.json")
        return path, (test if test.is_file() else None)
    return path, None


def _image_views(dataset: str, args: argparse.Namespace, limit: int | None, heldout: int):
    """(training Views, held-out Views) from photographs.

    NeRF folders use the test split as held-out views; other datasets hold out every 8th
    view (the LLFF convention) and train on the rest.
    """
    from ghap_jax.refine import Views, load_image_views

    train_src, test_src = _split_dataset(Path(dataset))
    load = {"background": args.background, "downscale": args.downscale}
    if test_src is not None:
        train = load_image_views(train_src, limit=limit, **load)
        held = load_image_views(test_src, limit=heldout, **load)
        return train, held
    every = load_image_views(train_src, **load)
    idx = list(range(len(every)))
    held_idx = idx[::8][:heldout]
    train_idx = [i for i in idx if i not in held_idx][:limit]
    if not train_idx:
        raise UsageError(f"{dataset}: too few views to hold some out")

    def pick(rows):
        return Views(every.images[rows], tuple(every.cameras[i] for i in rows),
                     every.alphas[rows], tuple(every.names[i] for i in rows))

    return pick(train_idx), pick(held_idx)


def _orbit(scene, n: int, args: argparse.Namespace, seed: int):
    from ghap_jax.cameras import orbit_cameras

    size = max(1, args.resolution // args.downscale)
    return orbit_cameras(scene, n, size, size, seed=seed)


def _teacher_views(teacher, args: argparse.Namespace, views: int, heldout: int, seed: int):
    """(training Views, held-out Views): renders of the teacher from two distinct orbit rigs."""
    from ghap_jax.refine import teacher_views

    rigs = [_orbit(teacher, n, args, seed + k) for k, n in ((0, views), (1, heldout))]
    return tuple(teacher_views(teacher, rig.cameras, background=args.background,
                               names=rig.names) for rig in rigs)


def _scores(scene, views, background) -> dict:
    from ghap_jax import metrics
    from ghap_jax.refine import evaluate

    scores = evaluate(scene, views, background=background,
                      with_lpips=metrics.lpips_available())
    return {k: (round(v, 4) if v is not None and math.isfinite(v) else None)
            for k, v in scores._asdict().items()}


def _refine_with_progress(scene, train, heldout, config):
    """`ghap_jax.refine.refine` with a step progress bar (loss, held-out PSNR) on stderr."""
    from tqdm import tqdm

    from ghap_jax.refine import refine

    with tqdm(total=config.steps, desc="refining", unit="step", leave=False, file=sys.stderr,
              disable=not sys.stderr.isatty()) as bar:
        def progress(step: int, total: int, loss: float, psnr) -> None:
            bar.update(step - bar.n)
            if step % 10 == 0 or step == total:
                bar.set_postfix(loss=f"{loss:.4f}",
                                psnr="-" if psnr is None else f"{psnr:.2f}", refresh=False)

        return refine(scene, train.images, train.cameras, config, heldout=heldout,
                      progress=progress)


def _refine_config(args: argparse.Namespace, steps: int):
    from ghap_jax.refine import RefineConfig

    try:
        return RefineConfig(steps=steps, train_geometry=args.train_geometry,
                            eval_every=max(args.eval_every, 0), background=args.background,
                            seed=args.seed or 0)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _refine_stage(scene, train, heldout, args, config) -> tuple:
    """Score, refine, score again: (refined scene, history, report fields)."""
    steps = config.steps
    before = _scores(scene, heldout, args.background)
    refined, history = _refine_with_progress(
        scene, train, heldout=heldout if config.eval_every else None, config=config)
    after = _scores(refined, heldout, args.background)
    fields = {
        "steps": steps, "train_views": len(train), "heldout_views": len(heldout),
        "resolution": [train.cameras[0].width, train.cameras[0].height],
        "background": list(args.background), "train_geometry": args.train_geometry,
        "refine_seconds": round(history.seconds + history.prepare_seconds, 3),
        "loss_first": round(float(history.loss[:10].mean()), 5) if steps else None,
        "loss_last": round(float(history.loss[-10:].mean()), 5) if steps else None,
        "before": before, "after": after,
    }
    return refined, history, fields


def _print_scores(report: dict) -> None:
    def line(s: dict) -> str:
        text = f"PSNR {s['psnr']} dB (masked {s['psnr_masked']}), SSIM {s['ssim']}"
        return text + (f", LPIPS {s['lpips']}" if s.get("lpips") is not None else "")

    if "before" in report:
        print(f"held-out ({report['heldout_views']} views, {report['resolution'][0]}x"
              f"{report['resolution'][1]}, background {report['background']}):")
        print(f"  before refinement: {line(report['before'])}")
        print(f"  after  refinement: {line(report['after'])}")
    else:
        print(f"{report['views']} views, {report['resolution'][0]}x{report['resolution'][1]}, "
              f"background {report['background']}: {line(report['scores'])}")
    if not report.get("lpips_available", True):
        from ghap_jax.metrics import LPIPS_MISSING
        print(f"  ({LPIPS_MISSING})")


def _targets(args: argparse.Namespace, teacher) -> tuple:
    """Training and held-out views from --images or from the teacher scene."""
    seed = args.seed or 0
    if getattr(args, "images", None):
        return _image_views(args.images, args, args.views, args.heldout)
    return _teacher_views(teacher, args, args.views or DEFAULT_VIEWS, args.heldout, seed)


def _write_refined(args: argparse.Namespace, refined, out: Path, t0: float, summary: str,
                   **fields) -> int:
    """Write a refined scene, then print its report (JSON, or a summary and the scores)."""
    from ghap_jax.io import write_scene
    from ghap_jax.metrics import lpips_available

    write_scene(refined, out)
    report = {"input": str(args.input), "output": str(out),
              "targets": "images" if args.images else "teacher", **fields,
              "seconds": round(time.perf_counter() - t0, 3),
              "lpips_available": lpips_available()}
    if args.json:
        print(json.dumps(report))
    else:
        print(summary)
        _print_scores(report)
    return EXIT_OK


def cmd_refine(args: argparse.Namespace) -> int:

    inp, out = Path(args.input), Path(args.output)
    _check_output(inp, out, args.force)
    config = _refine_config(args, args.steps)
    t0 = time.perf_counter()
    scene = _read(args.input)
    teacher = _read(args.teacher) if args.teacher else None
    train, heldout = _targets(args, teacher)
    t_targets = time.perf_counter() - t0
    refined, _, fields = _refine_stage(scene, train, heldout, args, config)
    summary = (f"{inp} -> {out}: {scene.count:,} Gaussians refined for {args.steps} steps on "
               f"{len(train)} {'images' if args.images else 'teacher'} views in "
               f"{fields['refine_seconds']:.1f} s")
    return _write_refined(args, refined, out, t0, summary, count=scene.count,
                          targets_seconds=round(t_targets, 3), **fields)


def cmd_compact(args: argparse.Namespace) -> int:

    inp, out = Path(args.input), Path(args.output)
    _check_amount(args)
    _check_output(inp, out, args.force)
    config = _reduce_config(args)
    refine_config = _refine_config(args, args.steps)
    t0 = time.perf_counter()
    scene = _read(args.input, args.on_invalid)
    reduced, info = _reduce_scene(args, scene, inp, config)
    t_reduce = time.perf_counter() - t0
    t1 = time.perf_counter()
    args.views = None if args.images else args.teacher_views
    train, heldout = _targets(args, scene)
    t_targets = time.perf_counter() - t1
    refined, _, fields = _refine_stage(reduced, train, heldout, args, refine_config)
    summary = (f"{inp} -> {out}: {info.input_count:,} -> {info.output_count:,} Gaussians; "
               f"reduction ({args.method}) {t_reduce:.1f} s, targets {t_targets:.1f} s, refinement "
               f"{fields['refine_seconds']:.1f} s ({args.steps} steps on {len(train)} views)")
    return _write_refined(args, refined, out, t0, summary, input_count=info.input_count,
                          output_count=info.output_count, method=args.method,
                          reduce_seconds=round(t_reduce, 3),
                          targets_seconds=round(t_targets, 3), **fields)


def cmd_eval(args: argparse.Namespace) -> int:
    from ghap_jax.cameras import load_cameras
    from ghap_jax.metrics import lpips_available
    from ghap_jax.refine import teacher_views

    if args.images and (args.cameras or args.orbit):
        raise UsageError("--cameras/--orbit go with --reference (--images has its cameras)")
    t0 = time.perf_counter()
    scene = _read(args.scene)
    if args.images:
        train_src, test_src = _split_dataset(Path(args.images))
        from ghap_jax.refine import load_image_views

        views = load_image_views(test_src or train_src, background=args.background,
                                 downscale=args.downscale)
    else:
        reference = _read(args.reference)
        if args.cameras:
            rig = load_cameras(args.cameras)
            size = args.resolution // args.downscale
            cams = [_fit_width(c, size) for c in rig.cameras]
            names = rig.names
        else:
            rig = _orbit(reference, args.orbit or 24, args, args.seed)
            cams, names = rig.cameras, rig.names
        views = teacher_views(reference, cams, background=args.background, names=names)
    scores = _scores(scene, views, args.background)
    report = {"scene": str(args.scene),
              "reference": str(args.images or args.reference),
              "views": len(views), "resolution": [views.cameras[0].width,
                                                  views.cameras[0].height],
              "background": list(args.background), "scores": scores,
              "lpips_available": lpips_available(),
              "seconds": round(time.perf_counter() - t0, 3)}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{args.scene} against {report['reference']}:")
        _print_scores(report)
    return EXIT_OK


def _fit_width(camera, width: int):
    from ghap_jax.cameras import resize

    height = max(1, round(camera.height * width / camera.width))
    return resize(camera, width, height)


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


def _add_reduce_options(red: argparse.ArgumentParser) -> None:
    """The reduction's options (shared by `reduce` and `compact`).

    --method picks GHAP or a baseline; GHAP's own options (--cost ... --preset) are
    rejected with a baseline, --significance-* with anything but significance.
    """
    _add_on_invalid(red)
    amount = red.add_mutually_exclusive_group(required=True)
    amount.add_argument("--ratio", type=float, help="fraction to keep, in (0, 1)")
    amount.add_argument("--count", type=int, help="exact number of Gaussians to keep")
    red.add_argument("--method", default="ghap",
                     choices=["ghap", "random", "opacity", "opacity-volume", "significance"],
                     help="ghap (default) merges Gaussians; the baselines keep a subset: "
                          "random (seeded by --seed), the most opaque, the largest opacity x "
                          "volume, or the highest LightGaussian global significance over "
                          "orbit views (data-free)")
    red.add_argument("--significance-views", type=_positive_int, default=None,
                     help="orbit views scored by --method significance (default 16, "
                          "baselines.DEFAULT_VIEWS)")
    red.add_argument("--significance-resolution", type=_positive_int, default=None,
                     help="their square image size in pixels (default 256, "
                          "baselines.DEFAULT_RESOLUTION)")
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
    red.add_argument("--seed", type=int, default=None,
                     help="GHAP initialisation, random baseline subset, significance orbit rig")
    red.add_argument("--appearance", choices=["nearest", "blend"], default=None,
                     help="blend (default): opacity-weighted colour, opacity "
                          "1 - prod(1 - alpha); nearest: copy the donor's (the reference)")
    red.add_argument("--opacity", choices=["nearest", "union", "ink", "coverage"],
                     default=None,
                     help="merged opacity, overriding --appearance: union 1 - prod(1 - alpha) "
                          "(default), ink (keeps the sum of opacity x projected area), "
                          "coverage (union weighted by each member's share of the area), "
                          "nearest")
    red.add_argument("--frobenius-unit", type=float, default=None,
                     help="frobenius cost unit in block Gaussian sizes (default 4; 0: the "
                          "scene's own units, as the released code)")
    red.add_argument("--weight", choices=["opacity", "ink"], default=None,
                     help="clustering weight: opacity (default, the paper) or ink (opacity x "
                          "projected area; can help scenes whose background is a few large "
                          "translucent Gaussians, costs 1-3 dB on compact objects)")
    red.add_argument("--covariance", choices=["auto", "mean", "moment"], default=None,
                     help="merged covariance: moment (default; covers the members), mean "
                          "(the released code's), auto (the cost's exact barycentre)")
    red.add_argument("--preset", choices=["default", "reference"], default="default",
                     help="reference: the released code's recipe (depth 10, atol 1e-5, "
                          "mean covariance, nearest-donor appearance)")


def build_parser() -> argparse.ArgumentParser:
    from ghap_jax.render_cli import add_render_arguments, run_render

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
    _add_reduce_options(red)
    red.add_argument("--stream", action=argparse.BooleanOptionalAction, default=None,
                     help="out of core: memory-map a binary .ply input and write the .ply "
                          "output batch by batch (same result as in memory). Default: on "
                          "when the input is larger than 1/16 of physical memory")
    red.add_argument("--force", action="store_true", help="replace an existing output")
    red.add_argument("--json", action="store_true", help="print one JSON object")
    red.set_defaults(run=cmd_reduce)

    conv = sub.add_parser("convert", help="convert between .ply, .splat and .spz")
    conv.add_argument("input")
    conv.add_argument("output", help="output file; the format follows its extension")
    conv.add_argument("--force", action="store_true", help="replace an existing output")
    _add_on_invalid(conv)
    conv.set_defaults(run=cmd_convert)

    ref = sub.add_parser("refine", help="fine-tune colour and opacity of a (reduced) scene")
    ref.add_argument("input", help="the scene to refine")
    ref.add_argument("output", help="output .ply (never the input; see --force)")
    src = ref.add_mutually_exclusive_group(required=True)
    src.add_argument("--teacher", metavar="FULL", help="data-free: renders of this full scene "
                     "from orbit cameras are the targets")
    src.add_argument("--images", metavar="DATASET", help="photographs: a NeRF folder or "
                     "transforms json, an INRIA cameras.json (images/ beside it), or COLMAP")
    ref.add_argument("--views", type=_positive_int, default=None,
                     help=f"training views (teacher default {DEFAULT_VIEWS}; images: all)")
    ref.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                     help=f"optimisation steps (default {DEFAULT_STEPS})")
    _add_view_options(ref, training=True)
    ref.add_argument("--force", action="store_true", help="replace an existing output")
    ref.set_defaults(run=cmd_refine)

    com = sub.add_parser("compact", help="reduce, then refine against the input's renders "
                         "(or photographs)")
    com.add_argument("input")
    com.add_argument("output", help="output .ply (never the input; see --force)")
    _add_reduce_options(com)
    csrc = com.add_mutually_exclusive_group()
    csrc.add_argument("--teacher-views", type=_positive_int, default=DEFAULT_VIEWS,
                      help=f"data-free training views of the input (default {DEFAULT_VIEWS})")
    csrc.add_argument("--images", metavar="DATASET", help="refine against photographs instead")
    com.add_argument("--steps", type=int, default=COMPACT_STEPS,
                     help=f"refinement steps (default {COMPACT_STEPS}; 0: reduce only)")
    _add_view_options(com, training=True, seed=False)  # --seed comes with the reduction
    com.add_argument("--force", action="store_true", help="replace an existing output")
    com.set_defaults(run=cmd_compact)

    ev = sub.add_parser("eval", help="score a scene against a reference scene or photographs")
    ev.add_argument("scene")
    esrc = ev.add_mutually_exclusive_group(required=True)
    esrc.add_argument("--reference", metavar="FULL", help="the scene whose renders are truth")
    esrc.add_argument("--images", metavar="DATASET", help="photographs (NeRF: the test split)")
    cams = ev.add_mutually_exclusive_group()
    cams.add_argument("--cameras", metavar="FILE", help="cameras for --reference renders "
                      "(resized to --resolution wide)")
    cams.add_argument("--orbit", type=_positive_int, default=None,
                      help="orbit cameras around the reference (default 24)")
    ev.add_argument("--seed", type=int, default=1000, help="orbit rig seed (default 1000)")
    _add_view_options(ev, training=False)
    ev.set_defaults(run=cmd_eval)

    ren = sub.add_parser("render", help="render a scene to PNGs")
    add_render_arguments(ren)
    ren.set_defaults(run=run_render)

    demo = sub.add_parser("demo", help="build a procedural scene, reduce it, write both")
    demo.add_argument("--out", default="ghap_demo", help="folder for full.ply, reduced.ply")
    demo.add_argument("--count", type=_positive_int, default=200_000)
    demo.add_argument("--views", type=int, default=4,
                      help="orbit views rendered before/after (0: none)")
    demo.set_defaults(run=cmd_demo)
    return parser


def _guarded(run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    from ghap_jax.cameras import CameraFormatError
    from ghap_jax.io import SceneFormatError
    from ghap_jax.splat import CapacityError

    try:
        return run(args)
    except UsageError as err:
        print(f"ghap-jax: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except (SceneFormatError, CameraFormatError, CapacityError) as err:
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
