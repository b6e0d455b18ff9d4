"""The real-image path on real images: fit a coarse scene to NeRF-synthetic lego, compact it.

1. Fit n Gaussians (initialised uniformly in the scene box) to the downscaled training photos
   (white background), training every parameter with the renderer's geometry gradients.
2. Reduce the fit to 10% with GHAP.
3. Refine the reduction's colour and opacity against the same training photos.
Reports test-split PSNR/SSIM of the fit, the reduction, and the refined reduction, and saves
the fit. No densification (a fixed count), so the fit itself is coarse.

  PYTHONPATH=. python benchmarks/fit_lego.py [--count 20000] [--downscale 8] [--steps 3000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LEGO = ROOT / ".." / "shared" / "data" / "nerf_synthetic_lego"
WHITE = (1.0, 1.0, 1.0)


def _progress(stage: str):
    start = time.perf_counter()

    def report(step: int, total: int, loss: float, psnr: float | None) -> None:
        if step % 250 == 0 or step == total:
            print(f"{stage} {step}/{total} loss {loss:.4f} "
                  f"({time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)
    return report


def main() -> None:
    from ghap_jax.io import write_scene
    from ghap_jax import reduce
    from ghap_jax.refine import RefineConfig, evaluate, load_image_views, refine
    from ghap_jax.scene import Scene

    p = argparse.ArgumentParser()
    p.add_argument("--count", type=int, default=20_000)
    p.add_argument("--downscale", type=int, default=8)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--refine-steps", type=int, default=1000)
    p.add_argument("--out", default="lego_fit.ply")
    args = p.parse_args()

    train = load_image_views(LEGO / "transforms_train.json", background=WHITE,
                             downscale=args.downscale)
    test = load_image_views(LEGO / "transforms_test.json", background=WHITE,
                            downscale=args.downscale)
    rng = np.random.default_rng(0)
    n = args.count
    lo, hi = np.array([-0.7, -1.2, -0.4]), np.array([0.7, 1.2, 1.1])  # lego's box
    init = Scene(means=rng.uniform(lo, hi, (n, 3)).astype(np.float32),
                 log_scales=np.full((n, 3), np.log(0.02), np.float32),
                 quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                 opacity_logits=np.full(n, -2.0, np.float32),
                 sh_dc=rng.normal(0, 0.2, (n, 3)).astype(np.float32),
                 sh_rest=np.zeros((n, 0, 3), np.float32))
    t0 = time.perf_counter()
    fit_cfg = RefineConfig(steps=args.steps, train_geometry=True, lr_means=1.6e-4,
                           lr_sh_dc=1e-2, lr_opacity=5e-2, background=WHITE, eval_every=0)
    fit, _ = refine(init, train.images, train.cameras, fit_cfg, progress=_progress("fit"))
    t_fit = time.perf_counter() - t0
    write_scene(fit, args.out)
    t0 = time.perf_counter()
    small, _ = reduce(fit, ratio=0.1)
    t_reduce = time.perf_counter() - t0
    t0 = time.perf_counter()
    refined, _ = refine(small, train.images, train.cameras,
                        RefineConfig(steps=args.refine_steps, background=WHITE, eval_every=0),
                        progress=_progress("refine"))
    t_refine = time.perf_counter() - t0
    row = {"count": n, "size": [train.cameras[0].width, train.cameras[0].height],
           "train_views": len(train), "test_views": len(test),
           "fit_steps": args.steps, "refine_steps": args.refine_steps,
           "fit_s": round(t_fit, 1), "reduce_s": round(t_reduce, 1),
           "refine_s": round(t_refine, 1)}
    for name, scene in (("fit", fit), ("reduced", small), ("refined", refined)):
        row[name] = evaluate(scene, test, background=WHITE).as_dict()
    print(json.dumps(row))


if __name__ == "__main__":
    main()
