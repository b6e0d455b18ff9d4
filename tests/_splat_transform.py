"""Locate and run PlayCanvas splat-transform for the interoperability tests.

CI installs it with `npm install --prefix .ci/node @playcanvas/splat-transform@3.7.0`
(see .ci/run). A missing tool fails the test with that instruction: it is never skipped.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

VERSION = "3.7.0"
ROOT = Path(__file__).resolve().parents[1]
INSTALL = f"npm install --prefix .ci/node @playcanvas/splat-transform@{VERSION}"


def splat_transform() -> Path:
    """The splat-transform executable (env GHAP_SPLAT_TRANSFORM, else .ci/node)."""
    import pytest

    candidate = Path(os.environ.get("GHAP_SPLAT_TRANSFORM",
                                    ROOT / ".ci" / "node" / "node_modules" / ".bin" /
                                    "splat-transform"))
    if not candidate.is_file() or shutil.which("node") is None:
        pytest.fail(f"splat-transform {VERSION} not found at {candidate} (needs node); "
                    f"install it from the repository root with: {INSTALL}")
    return candidate


def run(*args: str | os.PathLike, timeout: float = 120) -> str:
    """Run splat-transform on the CPU with `args`; returns stdout, raises on failure."""
    cmd = [str(splat_transform()), "-g", "cpu", "-w", "-q", *map(str, args)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr[-2000:]}")
    return done.stdout
