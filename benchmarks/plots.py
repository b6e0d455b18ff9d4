"""Pictures of bench_quality's results: the rate-distortion plot and one side-by-side view.

Reads benchmarks/quality.json and benchmarks/figures/view_<scene>.npz (both written by
bench_quality.py) and writes, next to RESULTS.md:

- figures/rd_<scene>.png: held-out PSNR against the kept fraction, one line per method
  (solid: no refinement; dashed markers: after the same refinement budget);
- figures/side_by_side_<scene>.png: one held-out view of the full scene, the default GHAP
  and the best non-GHAP method after refinement, each with its PSNR on that view.

Needs matplotlib (`pip install -e ".[plot]"`).

  PYTHONPATH=. python benchmarks/plots.py [--json benchmarks/quality.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FIGURES = HERE / "figures"
# The lines worth telling apart; every other method is drawn thin and grey.
HIGHLIGHT = ("ghap", "ghap-reference", "ghap-ink-opacity", "random", "opacity", "significance",
             "splat-transform-d", "splat-transform-adaptive")


def view_psnr(image: np.ndarray, reference: np.ndarray) -> float:
    """PSNR (dB) of one image in [0, 1] against a reference of the same shape."""
    mse = float(np.mean((np.asarray(image, np.float64) - reference) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def rd_series(rows: list[dict], scene: str, stage: str) -> dict[str, tuple[list, list]]:
    """Method -> (kept fractions, PSNRs) of one scene at one stage, sorted by fraction."""
    out: dict[str, tuple[list, list]] = {}
    for r in sorted((r for r in rows if r["scene"] == scene and r.get(stage)),
                    key=lambda r: r["ratio"]):
        xs, ys = out.setdefault(r["method"], ([], []))
        xs.append(r["ratio"])
        ys.append(r[stage]["psnr"])
    return out


def best_rival(rows: list[dict], scene: str, ratio: float, stage: str = "after") -> str | None:
    """The non-GHAP method with the highest PSNR at one scene, fraction and stage."""
    rivals = [r for r in rows if r["scene"] == scene and r["ratio"] == ratio and r.get(stage)
              and not r["method"].startswith("ghap")]
    return max(rivals, key=lambda r: r[stage]["psnr"])["method"] if rivals else None


def plot_rd(rows: list[dict], scene: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    before = rd_series(rows, scene, "before")
    for method, (xs, ys) in sorted(before.items()):
        main = method in HIGHLIGHT
        line, = ax.plot(xs, ys, "-o" if main else "-", lw=1.8 if main else 0.7,
                        ms=3, color=None if main else "0.7", label=method if main else None)
        for x, y in zip(*rd_series(rows, scene, "after").get(method, ([], []))):
            ax.plot([x], [y], marker="*", ms=9 if main else 5, color=line.get_color())
    ax.set_xscale("log")
    ax.set_xlabel("kept fraction ρ")
    ax.set_ylabel("held-out PSNR vs full scene (dB)")
    ax.set_title(f"{scene}: lines = no refinement, stars = after refinement")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_side_by_side(rows: list[dict], scene: str, views: Path, path: Path,
                      ratio: float = 0.1) -> bool:
    """Full | ghap | best non-GHAP rival after refinement; False when data is missing."""
    import matplotlib.pyplot as plt

    if not views.exists():
        return False
    images = np.load(views)
    rival = best_rival(rows, scene, ratio)
    names = [m for m in ("ghap", rival) if m and m in images.files]
    if not names:
        return False
    full = images["full"]
    fig, axes = plt.subplots(1, 1 + len(names), figsize=(3.2 * (1 + len(names)), 3.6))
    axes[0].imshow(np.clip(full, 0, 1))
    axes[0].set_title("full scene")
    for ax, name in zip(axes[1:], names):
        ax.imshow(np.clip(images[name], 0, 1))
        ax.set_title(f"{name} (ρ = {ratio}, refined)\n{view_psnr(images[name], full):.2f} dB"
                     " on this view", fontsize=9)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--json", type=Path, default=HERE / "quality.json")
    p.add_argument("--side-by-side-scene", default="biker")
    args = p.parse_args()
    rows = json.loads(args.json.read_text())["rows"]
    FIGURES.mkdir(exist_ok=True)
    for scene in sorted({r["scene"] for r in rows}):
        plot_rd(rows, scene, FIGURES / f"rd_{scene}.png")
        print(FIGURES / f"rd_{scene}.png")
    scene = args.side_by_side_scene
    out = FIGURES / f"side_by_side_{scene}.png"
    if plot_side_by_side(rows, scene, FIGURES / f"view_{scene}.npz", out):
        print(out)


if __name__ == "__main__":
    main()
