"""Cross-family refinement benchmark (issue 10): does the refinement gain hold on other rigs?

For each scene and variant: reduce with the default GHAP, render the teacher from the
variant's training rig, refine, then score reduce and compact on
- the same-family held-out rig (the training generator, another seed), and
- the cross-family rig (`rigs.cross_family_rig`: 4:3 images at 0.5x, 1x, 1.5x of the
  reference side, a narrow far lens and a wide close lens),
every (size, framing) cell reported separately. One JSON line per (scene, variant).

  PYTHONPATH=. python benchmarks/bench_crossrig.py --scenes donut --variants orbit sampled
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_quality import SCENES  # noqa: E402  (the same scene files)


def variants():
    """name -> (training rig kind, RefineConfig changes, use validation)."""
    return {
        "orbit": ("orbit", {}, False),
        "sampled": ("sampled", {}, False),
        "sampled+anchor": ("sampled", {"anchor_weight": 1.0}, False),
        "sampled+val": ("sampled", {"eval_every": 50}, True),
        "sampled+anchor+val": ("sampled", {"anchor_weight": 1.0, "eval_every": 50}, True),
    }


def run(scene_name: str, variant: str, args) -> dict:
    from ghap_jax import rigs
    from ghap_jax.cameras import orbit_cameras
    from ghap_jax.io import read_scene
    from ghap_jax.reduce import reduce
    from ghap_jax.refine import (RefineConfig, evaluate_groups, refine_views,
                                 teacher_rig_views, teacher_views)

    full = read_scene(SCENES[scene_name])
    reduced, _ = reduce(full, ratio=args.ratio)
    kind, changes, use_val = variants()[variant]
    t0 = time.perf_counter()
    res = args.resolution
    if kind == "orbit":
        train = [teacher_views(full, orbit_cameras(full, args.views, res, res, seed=0).cameras)]
        same = [teacher_views(full, orbit_cameras(full, args.heldout, res, res, seed=1).cameras)]
    else:
        cfg = rigs.RigConfig(resolution=res)
        train = teacher_rig_views(full, rigs.sample_rig(full, args.views, cfg, seed=0))
        same = teacher_rig_views(full, rigs.sample_rig(full, args.heldout, cfg, seed=1))
    validation = None
    if use_val:
        validation = teacher_rig_views(full, rigs.sample_rig(
            full, args.heldout, rigs.RigConfig(resolution=res, fov_range_deg=(20, 85),
                                               zoom_range=(0.3, 1.3)), seed=7))
    cross = {k: teacher_rig_views(full, v) for k, v in
             rigs.cross_family_rig(full, args.per_cell, res, seed=1000).items()}
    t_teacher = time.perf_counter() - t0
    config = dataclasses.replace(RefineConfig(steps=args.steps, eval_every=0), **changes)
    t0 = time.perf_counter()
    refined, hist = refine_views(reduced, train, config, validation=validation)
    t_refine = time.perf_counter() - t0
    row = {"scene": scene_name, "variant": variant, "ratio": args.ratio, "steps": args.steps,
           "views": args.views, "resolution": res, "teacher_s": round(t_teacher, 1),
           "refine_s": round(t_refine, 1), "best_step": hist.best_step, "cells": {}}
    for name, groups in [("same-family", same), *cross.items()]:
        b = evaluate_groups(reduced, groups).psnr
        a = evaluate_groups(refined, groups).psnr
        row["cells"][name] = [round(b, 3), round(a, 3)]
    return row


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--scenes", nargs="+", default=["donut"], choices=list(SCENES))
    p.add_argument("--variants", nargs="+", default=["orbit", "sampled"],
                   choices=list(variants()))
    p.add_argument("--ratio", type=float, default=0.1)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--views", type=int, default=48)
    p.add_argument("--heldout", type=int, default=12)
    p.add_argument("--per-cell", type=int, default=4)
    p.add_argument("--resolution", type=int, default=256)
    args = p.parse_args()
    print(f"# load {os.getloadavg()}", file=sys.stderr, flush=True)
    for scene in args.scenes:
        for variant in args.variants:
            print(json.dumps(run(scene, variant, args)), flush=True)


if __name__ == "__main__":
    main()
