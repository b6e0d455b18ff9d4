"""Readers bound allocation by the header before inflating or parsing: a small file whose
payload or header lies about its size is refused without allocating for the lie."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from ghap_jax.cameras import CameraFormatError
from ghap_jax.io import SceneFormatError, read_scene
from ghap_jax.io.spz import MAGIC
from ghap_jax.refine import read_image

REPO = Path(__file__).resolve().parents[1]


def _gzip_spz(path: Path, count: int, payload_bytes: int, degree: int = 0) -> None:
    """A gzip spz v3 whose header says `count` Gaussians, followed by `payload_bytes`
    zero bytes, compressed in 16 MiB pieces (the test never holds the payload)."""
    out = zlib.compressobj(9, zlib.DEFLATED, 31)
    parts = [out.compress(struct.pack("<IIIBBBB", MAGIC, 3, count, degree, 12, 0, 0))]
    piece = bytes(1 << 24)
    left = payload_bytes
    while left > 0:
        parts.append(out.compress(piece[:min(left, len(piece))]))
        left -= len(piece)
    parts.append(out.flush())
    path.write_bytes(b"".join(parts))


def _peak_rss_of_reading(path: Path) -> tuple[int, str]:
    """(growth of the peak resident set in bytes while reading `path`, the error message)
    in a fresh interpreter; the baseline is taken after the imports."""
    code = f"""
import json, resource
from ghap_jax.io import SceneFormatError, read_scene
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    read_scene({str(path)!r})
    message = ""
except SceneFormatError as err:
    message = str(err)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps([(after - before) * 1024, message]))
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, env={"PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu",
                                        "PATH": "/usr/bin:/bin"}, timeout=300)
    assert run.returncode == 0, run.stderr
    growth, message = json.loads(run.stdout.splitlines()[-1])
    return growth, message


def test_spz_bomb_is_refused_without_inflating_it(tmp_path):
    """10 Gaussians promised, 400 MB of payload: a valid 10-Gaussian file needs 230 bytes,
    so reading may not grow the peak by more than a few MB (the file itself is ~0.4 MB)."""
    bomb = tmp_path / "bomb.spz"
    _gzip_spz(bomb, 10, 400 << 20)
    assert bomb.stat().st_size < 1 << 20
    growth, message = _peak_rss_of_reading(bomb)
    assert "lying header" in message and str(bomb) in message
    assert growth < 24 << 20, f"peak grew by {growth / 2**20:.0f} MiB"


def test_spz_count_beyond_any_plausible_ratio_is_refused_before_inflating(tmp_path,
                                                                          monkeypatch):
    path = tmp_path / "lie.spz"
    _gzip_spz(path, 10**9, 0)
    inflated = []
    real = zlib.decompressobj

    class Counting:
        def __init__(self, *args, **kwargs):
            self._d = real(*args, **kwargs)

        def decompress(self, data, max_length=0):
            out = self._d.decompress(data, max_length)
            inflated.append(len(out))
            return out

        def __getattr__(self, name):
            return getattr(self._d, name)

    monkeypatch.setattr(zlib, "decompressobj", Counting)
    with pytest.raises(SceneFormatError, match="truncated or lying header"):
        read_scene(path)
    assert sum(inflated) == 16  # the header, nothing more


def test_spz_short_payload_is_truncated(tmp_path):
    path = tmp_path / "short.spz"
    _gzip_spz(path, 1000, 100)
    with pytest.raises(SceneFormatError, match="truncated"):
        read_scene(path)


def _ascii_ply(count: int, rows: int) -> bytes:
    props = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
             "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    head = ("ply\nformat ascii 1.0\n" + f"element vertex {count}\n"
            + "".join(f"property float {p}\n" for p in props) + "end_header\n")
    row = " ".join(["0.5"] * 7 + ["-3", "-3", "-3", "1", "0", "0", "0"]) + "\n"
    return (head + row * rows).encode()


@pytest.mark.parametrize("count", [10**12, 10**6])
def test_ascii_ply_lying_count_is_refused_before_parsing(tmp_path, count):
    path = tmp_path / "lie.ply"
    path.write_bytes(_ascii_ply(count, 3))
    with pytest.raises(SceneFormatError, match="truncated or lying header"):
        read_scene(path)


def test_ascii_ply_honest_count_reads(tmp_path):
    path = tmp_path / "ok.ply"
    path.write_bytes(_ascii_ply(3, 3)[:-1])  # no final newline: still a valid file
    scene = read_scene(path)
    assert scene.count == 3
    np.testing.assert_array_equal(scene.log_scales, np.full((3, 3), -3.0, np.float32))


def test_binary_ply_with_a_list_element_is_bounded(tmp_path):
    """A list element (faces) no longer switches the size check off."""
    path = tmp_path / "faces.ply"
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
            "element face 1000000000\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_bytes(head.encode() + bytes(4 + 100))
    with pytest.raises(SceneFormatError, match="face needs at least 1,000,000,000 bytes"):
        read_scene(path)


def test_image_bomb_is_refused_before_decoding(tmp_path):
    """A PNG header of 30000 x 30000 pixels over a tiny file: refused on one line naming
    the file (Pillow's own bomb guard would raise a non-OSError at 179 M pixels)."""
    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    for side in (30_000, 20_000):
        path = tmp_path / f"bomb{side}.png"
        path.write_bytes(b"\x89PNG\r\n\x1a\n"
                         + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0))
                         + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))
        with pytest.raises(CameraFormatError, match=f"{path.name}: .*pixel"):
            read_image(path, (0.0, 0.0, 0.0))
