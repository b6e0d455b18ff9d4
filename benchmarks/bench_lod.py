"""LOD chains: GHAP of the full scene vs GHAP of the previous level vs splat-transform's
`--decimate` chain (each level decimated from the previous one, the way users of the
streaming viewer build LODs), at equal counts, scored by PSNR against the full scene's
renders on orbit rigs at 256² and 512² (black background).

  PYTHONPATH=. python benchmarks/bench_lod.py [--scene biker] [--views 12]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
SCENES = {"biker": DATA / "3dgs_playcanvas_biker" / "biker_decoded_inria_sh0.ply",
          "donut": DATA / "3dgs_v3dg_donut" / "fused.ply"}
TOOL = ROOT / ".ci" / "node" / "node_modules" / ".bin" / "splat-transform"


def decimate_chain(path: Path, counts, work: Path) -> tuple[list, float]:
    """splat-transform 3.7.0 `-d N` of each level from the previous one; (scenes, seconds)."""
    from ghap_jax.io import read_scene

    scenes, source, t0 = [read_scene(path)], path, time.perf_counter()
    for i, count in enumerate(counts[1:], 1):
        out = work / f"st_{i}.ply"
        subprocess.run([str(TOOL), "-g", "cpu", "-w", "-q", str(source), "-d", str(count),
                        str(out)], check=True, stdout=subprocess.DEVNULL)
        scenes.append(read_scene(out))
        source = out
    return scenes, time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="biker", choices=sorted(SCENES))
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--fractions", default="1,0.5,0.25,0.125")
    p.add_argument("--out", type=Path)
    args = p.parse_args()

    from ghap_jax.io import read_scene
    from ghap_jax.lod import LodConfig, lod_levels, lod_report

    full = read_scene(SCENES[args.scene])
    fractions = tuple(float(f) for f in args.fractions.split(","))
    result = {"scene": args.scene, "load": open("/proc/loadavg").read().split()[:3],
              "views": args.views, "methods": {}}
    for source in ("full", "chain"):
        t0 = time.perf_counter()
        levels = [lv.scene for lv in lod_levels(full, LodConfig(fractions, source))]
        seconds = time.perf_counter() - t0
        result["methods"][f"ghap-{source}"] = {"seconds": round(seconds, 2),
                                               "levels": lod_report(full, levels,
                                                                    views=args.views)}
    counts = [lv["count"] for lv in result["methods"]["ghap-full"]["levels"]]
    with tempfile.TemporaryDirectory() as tmp:
        st_levels, seconds = decimate_chain(SCENES[args.scene], counts, Path(tmp))
    st_levels[0] = full
    assert [s.count for s in st_levels] == counts, [s.count for s in st_levels]
    result["methods"]["splat-transform-d-chain"] = {
        "seconds": round(seconds, 2), "levels": lod_report(full, st_levels, views=args.views)}
    return save(result, args.out or ROOT / "benchmarks" / f"lod_{args.scene}.json")


def save(result: dict, path: Path) -> int:
    """Write the result as JSON and print it; the exit code 0."""
    path.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
