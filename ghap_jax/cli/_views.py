"""Helpers shared by `refine`, `compact` and `eval`: view options, targets, the refinement
stage with its progress bar, and the score report."""

from __future__ import annotations

import argparse
import contextlib
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple

from ghap_jax.cli._common import (
    EXIT_OK,
    UsageError,
    add_json,
    parse_rgb,
    positive_int,
    print_json,
    progress_bar,
    report_skipped,
    tqdm_bar,
    write_scene,
)

DEFAULT_VIEWS = 48        # data-free teacher views for training
DEFAULT_HELDOUT = 12      # held-out views (never trained on)
DEFAULT_RESOLUTION = 256  # reference image side (before --downscale); rigs use 0.5x-2x
DEFAULT_STEPS = 1000
COMPACT_STEPS = 300  # of COMPACT_BATCH views each, on --crop windows
COMPACT_BATCH = 2    # views per compact step (two threads: about one view's time)


def add_view_options(p: argparse.ArgumentParser, *, training: bool, seed: bool = True,
                     batch: int = 1) -> None:
    """Image size, background and held-out options shared by refine, compact and eval."""
    p.add_argument("--resolution", type=positive_int, default=DEFAULT_RESOLUTION,
                   help=f"reference image side in pixels before --downscale; teacher views "
                        f"use 0.5x to 2x of it (default {DEFAULT_RESOLUTION})")
    p.add_argument("--downscale", type=positive_int, default=1,
                   help="shrink images and cameras by this integer factor (default 1)")
    p.add_argument("--background", type=parse_rgb, default=(0.0, 0.0, 0.0), metavar="R,G,B",
                   help="background composited behind scenes and transparent photos "
                        "(default 0,0,0; NeRF-synthetic uses 1,1,1)")
    if training:
        p.add_argument("--heldout", type=positive_int, default=DEFAULT_HELDOUT,
                       help=f"held-out views scored before/after (default {DEFAULT_HELDOUT})")
        p.add_argument("--eval-every", type=int, default=0,
                       help="also score held-out views every K steps (default: only "
                            "before and after)")
        p.add_argument("--train-geometry", action=argparse.BooleanOptionalAction,
                       default=True,
                       help="also train means, scales and rotations (default: on; "
                            "--no-train-geometry freezes them, as the paper's figure does)")
        p.add_argument("--crop", type=int, default=None, metavar="PX",
                       help="train teacher views larger than PX on a side on PX-square "
                            "windows of them, one window per step (default: --resolution / "
                            "--downscale, so the 2x views cost a quarter; 0: whole views; "
                            "with --images the default is 0)")
        p.add_argument("--batch", type=positive_int, default=batch, metavar="N",
                       help=f"views per refinement step, their gradients averaged and "
                            f"computed on N threads at once (default {batch})")
        if seed:
            p.add_argument("--seed", type=int, default=None, help="camera rig and order seed")
    add_json(p)


def orbit_size(args: argparse.Namespace) -> int:
    """Square orbit image side: --resolution shrunk by --downscale."""
    return max(1, args.resolution // args.downscale)


def add_cameras_option(p: argparse.ArgumentParser) -> None:
    """`--cameras FILE`: the scene's cameras for the teacher renders (no orbit then)."""
    p.add_argument("--cameras", metavar="FILE",
                   help="the scene's cameras (INRIA cameras.json, COLMAP sparse/0, NeRF "
                        "transforms): the teacher renders at those poses and at jittered poses "
                        "between them, at their own size capped at 2x --resolution; every 8th "
                        "camera and novel poses between cameras are held out (default: the "
                        "data-free sampled rig; an INRIA output folder brings its own)")


def resolve_input(args: argparse.Namespace) -> Path:
    """The scene file of `args.input`: an INRIA output folder becomes its latest
    point_cloud.ply, and its cameras.json becomes --cameras unless one was given."""
    from ghap_jax import rigs
    from ghap_jax.cameras import CameraFormatError

    inp = Path(args.input)
    if not rigs.is_inria_output(inp):
        return inp
    try:
        ply, cams = rigs.inria_output(inp)
    except CameraFormatError as err:
        raise UsageError(str(err)) from None
    if getattr(args, "cameras", None) is None and cams is not None:
        args.cameras = str(cams)
    return ply


def target_config(args: argparse.Namespace, views: int | None):
    """The `targets.TargetConfig` of the parsed options."""
    from ghap_jax.targets import TargetConfig

    return TargetConfig(views=views or DEFAULT_VIEWS,
                        heldout=getattr(args, "heldout", DEFAULT_HELDOUT),
                        resolution=args.resolution, downscale=args.downscale,
                        seed=getattr(args, "seed", None) or 0)


def skipped_frames(images) -> int:
    """How many frames the photograph dataset (or one camera file of it) `images` lists with
    no image file; they are skipped (as `train` skips them), and stderr says so."""
    from ghap_jax.refine import dataset_missing

    listed, missing = dataset_missing(images)
    report_skipped(missing, listed)
    return missing


class _Cancelled(Exception):
    """Raised in the teacher's render thread when its caller gave up (an error, Ctrl-C)."""


def targets(args: argparse.Namespace, teacher, student=None):
    """`targets.Targets` from --images (photographs; no cross-family rig) or from renders
    of `teacher` (data-free rigs, or --cameras); see `targets_ahead`."""
    with targets_ahead(args, teacher) as pending:
        return pending.wait(student)


class PendingTargets(NamedTuple):
    """Teacher targets being rendered (`targets_ahead`).

    Attributes:
      rigs: the `targets.Rigs` being rendered (None for photographs).
      wait: wait(student=None) -> `targets.Targets`.
    """

    rigs: Any
    wait: Callable


def photograph_cameras(dataset: str) -> tuple:
    """The training cameras of a photograph dataset (`--images`), read without its images."""
    from ghap_jax.cameras import load_cameras
    from ghap_jax.refine import split_dataset

    return tuple(load_cameras(split_dataset(dataset)[0]).cameras)


@contextlib.contextmanager
def targets_ahead(args: argparse.Namespace, teacher) -> Iterator[PendingTargets]:
    """Start the teacher's renders on a thread now; yield `PendingTargets`, whose
    `wait(student=None)` shows their progress bar (from the views already rendered), waits
    and returns the `targets.Targets`. `compact` reduces meanwhile: the renders fill the
    core that the reduction's single-threaded compilations leave idle.

    Given `student` (the scene to refine), `wait` compiles its scoring programs on another
    thread while the rest of the teacher renders; the capacities they were compiled for are
    kept in `args.scoring_capacities` for `refine_stage`. Leaving the block early (an
    error, Ctrl-C) stops the renders after the views in flight. Photographs (--images) are
    loaded by `wait`.
    """
    from concurrent.futures import ThreadPoolExecutor

    from ghap_jax.cameras import load_cameras
    from ghap_jax.metrics import lpips_available
    from ghap_jax.refine import image_views
    from ghap_jax.targets import (Targets, compile_scene_scoring, target_rigs,
                                  teacher_targets)

    if getattr(args, "images", None):
        def photographs(student=None):
            args.skipped_frames = skipped_frames(args.images)
            train, held = image_views(args.images, background=args.background,
                                      downscale=args.downscale, limit=args.views,
                                      heldout=args.heldout, skip_missing=True)
            return Targets(train=[train], same_family=[held], validation=[], cross_family={})
        yield PendingTargets(None, photographs)
        return
    cameras = load_cameras(args.cameras) if getattr(args, "cameras", None) else None
    config = target_config(args, args.views)
    prebuilt = target_rigs(teacher, config, cameras=cameras)
    stop = threading.Event()  # the caller gave up: render and compile no further
    lock, shown = threading.Lock(), {"bar": None, "seen": None}

    def report(done: int, total: int) -> None:
        if stop.is_set():
            raise _Cancelled
        with lock:
            shown["seen"] = (done, total)
            if shown["bar"] is not None:
                shown["bar"](done, total)

    pool = ThreadPoolExecutor(2)
    rendering = pool.submit(teacher_targets, teacher, config, background=args.background,
                            progress=report, prebuilt=prebuilt)

    def wait(student=None):
        with progress_bar("view", "teacher views") as bar:
            with lock:
                shown["bar"] = bar
                if shown["seen"] is not None:
                    bar(*shown["seen"])
            # the compiler runs on one core while the teacher's renders use the rest; a
            # failure there resurfaces (and is reported) when scoring compiles it again
            ahead = None if student is None else pool.submit(
                compile_scene_scoring, student, prebuilt, background=args.background,
                with_lpips=lpips_available(), stop=stop.is_set)
            try:
                got = rendering.result()
            finally:
                with lock:
                    shown["bar"] = None
        if ahead is not None and ahead.exception() is None:
            args.scoring_capacities = ahead.result()
        return got

    try:
        yield PendingTargets(prebuilt, wait)
    finally:
        stop.set()  # a no-op once both are done; else they end after the work in flight
        pool.shutdown(wait=True, cancel_futures=True)


def default_crop(args: argparse.Namespace) -> int:
    """--crop, or its default: the reference side for teacher targets, 0 for photographs
    (whose windows were not measured)."""
    if args.crop is not None:
        return args.crop
    return 0 if getattr(args, "images", None) else orbit_size(args)


def refine_config(args: argparse.Namespace, steps: int):
    """The `RefineConfig` of the parsed options (a refused value is a `UsageError`)."""
    from ghap_jax.refine import RefineConfig

    try:
        return RefineConfig(steps=steps, train_geometry=args.train_geometry,
                            eval_every=max(args.eval_every, 0), background=args.background,
                            seed=args.seed or 0, crop=default_crop(args),
                            batch=args.batch)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _refine_with_progress(scene, targets, config, capacities=None):
    """`ghap_jax.refine.refine_views` with a step progress bar (loss, PSNR, ETA) on stderr;
    validation views (when there are any) choose the returned step."""
    from ghap_jax.refine import refine_views

    heldout = targets.same_family if config.eval_every else None
    with tqdm_bar(config.steps, "refining", "step") as bar:
        def progress(step: int, total: int, loss: float, psnr) -> None:
            bar.update(step - bar.n)
            if step % 10 == 0 or step == total:
                bar.set_postfix(loss=f"{loss:.4f}",
                                psnr="-" if psnr is None else f"{psnr:.2f}", refresh=False)

        return refine_views(scene, targets.train, config, heldout=heldout,
                            validation=targets.validation or None, progress=progress,
                            score_capacities=capacities)


def _cross_report(scores: dict) -> dict:
    return {"cells": scores["cross_family"], "mean": scores["cross_family_mean"],
            "min_psnr": scores["cross_family_min_psnr"]}


def refine_stage(scene, targets, args, config) -> tuple:
    """Score (both families), refine, score again: (refined scene, history, report fields).

    "before"/"after" are the same-family held-out scores (with LPIPS where installed);
    "cross_family" holds the scores of every cell of the cross-family rig, before and after.
    """
    from ghap_jax.metrics import lpips_available
    from ghap_jax.targets import score_families, scoring_capacities

    lp = lpips_available()
    steps = config.steps
    first = targets.train[0].cameras[0]
    # before and after share one renderer per scoring canvas (same Gaussian count)
    caps = getattr(args, "scoring_capacities", None) or scoring_capacities(scene, targets)
    with progress_bar("view", "scoring the reduced scene") as bar:
        before = score_families(scene, targets, background=args.background, with_lpips=lp,
                                capacities=caps, progress=bar)
    refined, history = _refine_with_progress(scene, targets, config, caps)
    with progress_bar("view", "scoring the refined scene") as bar:
        after = score_families(refined, targets, background=args.background, with_lpips=lp,
                               capacities=caps, progress=bar)
    fields = {
        "steps": steps, "train_views": sum(len(v) for v in targets.train),
        "heldout_views": sum(len(v) for v in targets.same_family),
        "validation_views": sum(len(v) for v in targets.validation),
        "resolution": ([first.width, first.height] if len(targets.train) == 1
                       else [orbit_size(args)] * 2),
        "train_sizes": sorted({(v.images.shape[2], v.images.shape[1])
                               for v in targets.train}),
        "background": list(args.background), "train_geometry": args.train_geometry,
        "crop": config.crop, "batch": config.batch,
        "skipped_frames": getattr(args, "skipped_frames", 0),
        "refine_seconds": round(history.seconds + history.prepare_seconds, 3),
        "best_step": history.best_step,
        "loss_first": round(float(history.loss[:10].mean()), 5) if steps else None,
        "loss_last": round(float(history.loss[-10:].mean()), 5) if steps else None,
        "before": before["same_family"], "after": after["same_family"],
        "cross_family": ({"before": _cross_report(before), "after": _cross_report(after)}
                         if targets.cross_family else None),
    }
    return refined, history, fields


def print_scores(report: dict) -> None:
    """Print the scores of a refine/compact report (before/after) or an eval report."""
    def line(s: dict) -> str:
        text = f"PSNR {s['psnr']} dB (masked {s['psnr_masked']}), SSIM {s['ssim']}"
        return text + (f", LPIPS {s['lpips']}" if s.get("lpips") is not None else "")

    if "before" in report:
        print(f"held-out ({report['heldout_views']} views, {report['resolution'][0]}x"
              f"{report['resolution'][1]}, background {report['background']}):")
        print(f"  before refinement: {line(report['before'])}")
        print(f"  after  refinement: {line(report['after'])}")
        cross = report.get("cross_family")
        if cross:
            print("cross-family views (other sizes, lenses and distances), PSNR dB:")
            for cell, b in cross["before"]["cells"].items():
                a = cross["after"]["cells"][cell]
                print(f"  {cell:>20}: {b['psnr']} -> {a['psnr']}")
    else:
        print(f"{report['views']} views, {report['resolution'][0]}x{report['resolution'][1]}, "
              f"background {report['background']}: {line(report['scores'])}")
        if report.get("same_family"):
            print(f"same-family views (compact's held-out rig): {line(report['same_family'])}")
        if report.get("cross_family"):
            print("cross-family views (other sizes, lenses and distances), PSNR dB:")
            for cell, got in report["cross_family"]["cells"].items():
                print(f"  {cell:>20}: {got['psnr']}")
    if not report.get("lpips_available", True):
        from ghap_jax.metrics import LPIPS_MISSING
        print(f"  ({LPIPS_MISSING})")


def write_refined(args: argparse.Namespace, refined, out: Path, t0: float, summary: str,
                  **fields) -> int:
    """Write a refined scene, then print its report (JSON, or a summary and the scores)."""
    from ghap_jax.metrics import lpips_available

    write_scene(refined, out)
    report = {"input": str(args.input), "output": str(out),
              "targets": "images" if args.images else "teacher", **fields,
              "seconds": round(time.perf_counter() - t0, 3),
              "lpips_available": lpips_available()}
    if args.json:
        print_json(report)
    else:
        print(summary)
        print_scores(report)
    return EXIT_OK
