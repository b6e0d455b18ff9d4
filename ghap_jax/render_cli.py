"""The `ghap-jax render` subcommand: arguments and implementation (wired into cli.py).

`ghap-jax render SCENE (--cameras FILE_OR_DIR | --orbit N) [--width W --height H]
[--background r,g,b] --out DIR [--save-float]` writes one PNG per camera, named after the
camera's `img_name` (or its index), and with `--save-float` the float32 (H, W, 3) image as
`.npy` next to it. Exit codes: 0 success, 1 data error (one line on stderr), 2 usage error.
"""

from __future__ import annotations

import argparse
import re
import struct
import sys
import zlib
from pathlib import Path

import numpy as np


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `render` subcommand's arguments to `parser`."""
    parser.add_argument("scene", help="scene file (.ply, ... as read by ghap_jax.io)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--cameras", metavar="FILE_OR_DIR",
                     help="INRIA cameras.json, NeRF transforms_*.json, or a COLMAP folder")
    src.add_argument("--orbit", type=int, metavar="N",
                     help="render N cameras on a sphere around the scene")
    parser.add_argument("--width", type=int, help="image width (orbit default 512; with "
                        "--cameras the cameras are resized)")
    parser.add_argument("--height", type=int, help="image height (default: keep aspect)")
    parser.add_argument("--background", default="0,0,0", metavar="R,G,B",
                        help="background colour in [0, 1] (default 0,0,0)")
    parser.add_argument("--seed", type=int, default=0, help="orbit rig seed (default 0)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--save-float", action="store_true",
                        help="also write the float32 image as .npy")


def _parse_background(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"--background expects r,g,b, got {text!r}")
    vals = tuple(float(p) for p in parts)
    if not all(0.0 <= v <= 1.0 for v in vals):
        raise ValueError(f"--background values must lie in [0, 1], got {text!r}")
    return vals  # type: ignore[return-value]


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W, 3) float image in [0, 1] (clipped) as an 8-bit RGB PNG (zlib only)."""
    img = np.clip(np.rint(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    Path(path).write_bytes(png)


def _safe_name(name: str, index: int) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).stem if name else "").strip("._")
    return stem or f"{index:05d}"


def run_render(args: argparse.Namespace) -> int:
    """Run `ghap-jax render` for parsed arguments; returns the exit code (0, 1 or 2)."""
    from ghap_jax import cameras as cam_mod
    from ghap_jax import splat

    try:
        background = _parse_background(args.background)
        if args.orbit is not None and args.orbit < 1:
            raise ValueError("--orbit must be at least 1")
        for opt in ("width", "height"):
            val = getattr(args, opt)
            if val is not None and val < 1:
                raise ValueError(f"--{opt} must be positive")
    except ValueError as exc:
        print(f"ghap-jax render: error: {exc}", file=sys.stderr)
        return 2

    from ghap_jax.io import SceneFormatError, read_scene

    try:
        scene = read_scene(args.scene)
        if args.orbit is not None:
            width = args.width or 512
            height = args.height or width
            rig = cam_mod.orbit_cameras(scene, args.orbit, width, height,
                                       seed=getattr(args, "seed", 0))
        else:
            rig = cam_mod.load_cameras(args.cameras)
            if len(rig) == 0:
                raise cam_mod.CameraFormatError(f"{args.cameras}: no cameras")
            if args.width or args.height:
                rig = cam_mod.CameraSet(tuple(_resized(c, args.width, args.height) for c in rig),
                                        rig.names, rig.image_paths)
    except (SceneFormatError, cam_mod.CameraFormatError, OSError, ValueError) as exc:
        print(f"ghap-jax render: error: {_one_line(exc)}", file=sys.stderr)
        return 1

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        config = splat.RenderConfig()
        by_size: dict[tuple[int, int], splat.Capacity] = {}
        used: set[str] = set()
        for i, (camera, name) in enumerate(zip(rig.cameras, rig.names)):
            key = (camera.width, camera.height)
            if key not in by_size:
                same = [c for c in rig.cameras if (c.width, c.height) == key]
                by_size[key] = splat.estimate_capacity(scene, same, config)
            result, by_size[key] = splat.render_with_capacity(
                scene, camera, background=background, config=config, capacity=by_size[key])
            stem = _safe_name(name, i)
            if stem in used:
                stem = f"{stem}_{i:05d}"
            used.add(stem)
            image = np.asarray(result.image, np.float32)
            write_png(out / f"{stem}.png", image)
            if args.save_float:
                np.save(out / f"{stem}.npy", image)
    except (OSError, splat.CapacityError) as exc:
        print(f"ghap-jax render: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    return 0


def _resized(camera, width: int | None, height: int | None):
    from ghap_jax.cameras import resize

    if width and not height:
        height = max(1, round(camera.height * width / camera.width))
    if height and not width:
        width = max(1, round(camera.width * height / camera.height))
    return resize(camera, width, height)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (`python -m ghap_jax.render_cli`); `ghap-jax render` is the same."""
    parser = argparse.ArgumentParser(prog="ghap-jax render",
                                     description="Render a 3DGS scene from cameras.")
    add_render_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return run_render(args)


if __name__ == "__main__":
    sys.exit(main())
