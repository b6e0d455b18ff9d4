"""`ghap-jax report SMALL [SMALL ...] --reference FULL OUT.html`: a self-contained visual report.

Renders the full scene and each reduced one from two orbit rigs (wide, and close-up at
another size and field of view), and writes one HTML file with full | reduced | difference
images, per-view PSNR, SSIM and LPIPS, a rate-distortion plot (two or more reduced scenes;
needs matplotlib) and the run's settings. Exit codes: 0 written; 1 a scene that cannot be
read or an output that cannot be written; 2 bad arguments or an output that exists (without
--force), is a folder, has no folder, is not .html or is one of the inputs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ghap_jax.cli._common import EXIT_OK, UsageError, add_force, parse_rgb, positive_int


def add_parser(subparsers) -> None:
    """Register `report`."""
    parser = subparsers.add_parser(
        "report", help="an HTML report of reduced scenes against the full one",
        usage="ghap-jax report SMALL [SMALL ...] --reference FULL OUT.html [options]",
        description="Write one self-contained HTML file (inline images and CSS, no network "
                    "references) comparing reduced scenes with the full scene.")
    parser.add_argument("paths", nargs="*", metavar="SMALL",
                        help="reduced scene files; the last path of the command is OUT.html")
    # argparse cannot take positionals after an option once `paths` matched, so the paths
    # that follow FULL are collected here and joined to `paths` (see `_paths`).
    parser.add_argument("--reference", required=True, nargs="+", metavar=("FULL", "PATH"),
                        help="the full scene the reduced ones are compared against")
    parser.add_argument("--views", type=positive_int, default=3,
                        help="views per camera rig (two rigs; default 3)")
    parser.add_argument("--width", type=positive_int, default=320,
                        help="width of the wide rig's images (height 3/4 of it; the close "
                             "rig is square, 4/5 of it); default 320")
    parser.add_argument("--background", type=parse_rgb, default=(0.0, 0.0, 0.0),
                        metavar="R,G,B", help="background colour in [0, 1] (default 0,0,0)")
    parser.add_argument("--heat-max", type=float, default=0.25,
                        help="difference shown at the top of the heat map (default 0.25)")
    parser.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    add_force(parser)
    parser.set_defaults(run=run)


def _paths(args: argparse.Namespace) -> tuple[Path, list[Path], Path]:
    """(FULL, the reduced scenes, the checked output path); usage errors before any work."""
    reference, *after = args.reference
    paths = [*args.paths, *after]
    if len(paths) < 2:
        raise UsageError("report: give at least one reduced scene and then OUT.html")
    *smalls, out = (Path(p) for p in paths)
    if out.suffix.lower() not in (".html", ".htm"):
        raise UsageError(f"{out}: the last path is the output and must end in .html")
    if not out.parent.is_dir():
        raise UsageError(f"{out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise UsageError(f"{out}: is a folder, not a file")
    inputs = [*smalls, Path(reference)]
    if out.exists():
        if any(p.exists() and p.resolve() == out.resolve() for p in inputs):
            raise UsageError(f"{out}: refusing to overwrite an input scene")
        if not args.force:
            raise UsageError(f"{out}: exists (pass --force to replace it)")
    if not args.heat_max > 0.0:
        raise UsageError(f"--heat-max must be positive, got {args.heat_max}")
    return Path(reference), smalls, out


def run(args: argparse.Namespace) -> int:
    """Build and write the report; print one summary line per reduced scene."""
    reference, smalls, out = _paths(args)
    from ghap_jax.report import ReportConfig, build_report, default_rigs, write_report

    config = ReportConfig(rigs=default_rigs(args.views, args.width), background=args.background,
                          heat_max=args.heat_max, lpips=not args.no_lpips)
    report = build_report(smalls, reference, config)
    write_report(report, out)
    for scene in report.scenes:
        lpips = scene.mean("lpips")
        print(f"{scene.path}: {scene.count:,} Gaussians, mean PSNR {scene.mean('psnr'):.2f} dB, "
              f"SSIM {scene.mean('ssim'):.4f}"
              + (f", LPIPS {lpips:.4f}" if lpips is not None else ""))
    if report.lpips_note:
        print(f"note: {report.lpips_note}")
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, "
          f"{sum(len(s.views) for s in report.scenes)} views)")
    return EXIT_OK
