"""Score the refined scenes that `bench_crossrig.py` kept on square outside-in orbits.

The orbits (24 views at 160², 12 at 384²) belong to neither the sampled training rig nor the
cross-family cells that variants were chosen on, so they check a choice independently.

  PYTHONPATH=. python benchmarks/crossrig_orbits.py --scene biker \\
      --variants sampled-l4 sampled-l4+geom sampled-l2+geom --cache /tmp/t4/cr
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_crossrig import load_cached, refined_suffix  # noqa: E402  (its cache)
from bench_quality import SCENES  # noqa: E402  (the same scene files)

ORBITS = ((160, 24), (384, 12))  # (side px, views); each orbit's seed is its side


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--scene", default="donut", choices=list(SCENES))
    p.add_argument("--variants", nargs="+", default=["sampled"])
    p.add_argument("--ratio", type=float, default=0.1)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "bench_crossrig"))
    args = p.parse_args()
    import jax

    from ghap_jax.cameras import orbit_cameras
    from ghap_jax.io import read_scene
    from ghap_jax.refine import evaluate_groups, teacher_views

    full = read_scene(SCENES[args.scene])
    scenes = {"reduce": load_cached(args, args.scene, "reduced"),
              **{v: load_cached(args, args.scene, refined_suffix(v, args.steps))
                 for v in args.variants}}
    for side, n in ORBITS:
        views = teacher_views(full, orbit_cameras(full, n, side, side, seed=side).cameras)
        row = {"scene": args.scene, "orbit": f"{side}x{side}", "views": n}
        for name, scene in scenes.items():
            row[name] = round(evaluate_groups(scene, [views]).psnr, 3)
            jax.clear_caches()  # every scene size compiles its own renderer
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
