"""Side-by-side picture of a compaction at two resolutions: full | reduce | compact.

Reads what `bench_crossrig.py` kept in its cache (the reduced scene, the refined scene of one
variant, the teacher renders of the cross-family rig), renders the reduced and refined scenes
from one camera of two cross-family cells and writes
benchmarks/figures/compact_<scene>.png, each panel titled with its PSNR against the full
scene's render.

  PYTHONPATH=. python benchmarks/fig_compact.py --scene sh3 --variant sampled
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_crossrig import load_cached, refined_suffix  # noqa: E402  (its cache)

FIGURES = Path(__file__).resolve().parent / "figures"


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ghap_jax.metrics import psnr
    from ghap_jax.refine import render_all

    p = argparse.ArgumentParser()
    p.add_argument("--scene", default="sh3")
    p.add_argument("--variant", default="sampled")
    p.add_argument("--ratio", type=float, default=0.1)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--per-cell", type=int, default=4)
    p.add_argument("--cells", nargs=2, default=["128x96/wide", "384x288/wide"])
    p.add_argument("--view", type=int, default=0, help="camera index within each cell")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "bench_crossrig"))
    args = p.parse_args()
    reduced = load_cached(args, args.scene, "reduced")
    refined = load_cached(args, args.scene, refined_suffix(args.variant, args.steps))
    cross = load_cached(args, args.scene, f"cross{args.per_cell}")
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.6), squeeze=False)
    for row, cell in enumerate(args.cells):
        views = cross[cell][0]
        cam, full = views.cameras[args.view], views.images[args.view]
        panels = [("full", full, None)]
        for name, scene in (("reduce", reduced), (f"compact ({args.variant})", refined)):
            img = render_all(scene, [cam])[0][0]
            panels.append((name, img, float(psnr(img, full))))
        for ax, (name, img, score) in zip(axes[row], panels):
            ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
            label = f"{name}, {cam.width}x{cam.height}"
            ax.set_title(label if score is None else f"{label}: {score:.2f} dB", fontsize=10)
            ax.axis("off")
    fig.suptitle(f"{args.scene} at {args.ratio:g} kept ({reduced.count:,} Gaussians), "
                 f"cross-family views", fontsize=11)
    fig.tight_layout()
    FIGURES.mkdir(exist_ok=True)
    out = FIGURES / f"compact_{args.scene}.png"
    fig.savefig(out, dpi=100)
    print(out)


if __name__ == "__main__":
    main()
