"""`ghap-jax render` (ghap_jax.cli.render) on a small real scene."""

from __future__ import annotations

import argparse
import struct
import zlib

import numpy as np
import pytest

from ghap_jax import cameras as C
from ghap_jax import splat
from ghap_jax.cli.render import add_arguments as add_render_arguments
from ghap_jax.cli.render import run as run_render
from ghap_jax.io.png import write_png

try:
    from tests._scenes import SH3, load_ply_scene, subsample
except ImportError:  # tests/ on sys.path instead of the repository root
    from _scenes import SH3, load_ply_scene, subsample


def read_png(path) -> np.ndarray:
    """Decode the 8-bit RGB PNGs write_png makes (filter type 0 rows)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    off, idat, size = 8, b"", None
    while off < len(data):
        (length,) = struct.unpack(">I", data[off:off + 4])
        tag, body = data[off + 4:off + 8], data[off + 8:off + 8 + length]
        crc = struct.unpack(">I", data[off + 8 + length:off + 12 + length])[0]
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF
        if tag == b"IHDR":
            size = struct.unpack(">II", body[:8])
            assert body[8:10] == b"\x08\x02"
        elif tag == b"IDAT":
            idat += body
        off += 12 + length
    w, h = size
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 3 * w + 1)
    assert np.all(raw[:, 0] == 0)
    return raw[:, 1:].reshape(h, w, 3)


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    """A 2,000-Gaussian SH-3 subset written as an INRIA PLY."""
    from plyfile import PlyData, PlyElement

    sc = subsample(load_ply_scene(SH3), 2000, seed=3)
    n = sc.count
    rest = np.asarray(sc.sh_rest).transpose(0, 2, 1).reshape(n, -1)  # channel-major
    cols = {"x": sc.means[:, 0], "y": sc.means[:, 1], "z": sc.means[:, 2]}
    cols.update({f"f_dc_{i}": sc.sh_dc[:, i] for i in range(3)})
    cols.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    cols["opacity"] = sc.opacity_logits
    cols.update({f"scale_{i}": sc.log_scales[:, i] for i in range(3)})
    cols.update({f"rot_{i}": sc.quats[:, i] for i in range(4)})
    arr = np.empty(n, dtype=[(k, "f4") for k in cols])
    for k, v in cols.items():
        arr[k] = v
    path = tmp_path_factory.mktemp("scene") / "point_cloud.ply"
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    return path, sc


def parse(argv):
    parser = argparse.ArgumentParser(prog="ghap-jax render")
    add_render_arguments(parser)
    return parser.parse_args([str(a) for a in argv])


def test_orbit_writes_png_and_float(scene_file, tmp_path):
    path, scene = scene_file
    out = tmp_path / "renders"
    code = run_render(parse([path, "--orbit", 2, "--width", 24, "--height", 16, "--out", out,
                             "--save-float", "--background", "0,0,1"]))
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["orbit_000.npy", "orbit_000.png",
                                                     "orbit_001.npy", "orbit_001.png"]
    img = np.load(out / "orbit_001.npy")
    assert img.shape == (16, 24, 3) and img.dtype == np.float32
    cam = C.orbit_cameras(scene, 2, 24, 16, seed=0)[1]
    expect = np.asarray(splat.render(scene, cam, background=(0, 0, 1)).image)
    np.testing.assert_allclose(img, expect, atol=1e-5)
    png = read_png(out / "orbit_001.png")
    np.testing.assert_array_equal(png, np.clip(np.rint(img * 255), 0, 255).astype(np.uint8))


def test_cameras_file_names_outputs(scene_file, tmp_path):
    path, scene = scene_file
    rig = C.orbit_cameras(scene, 2, 48, 32, seed=4)
    cam_file = tmp_path / "cameras.json"
    C.save_inria_cameras(cam_file, rig, names=["view a", "frames/b.png"])
    out = tmp_path / "o"
    assert run_render(parse([path, "--cameras", cam_file, "--width", 24, "--out", out])) == 0
    assert sorted(p.name for p in out.iterdir()) == ["b.png", "view_a.png"]
    assert read_png(out / "b.png").shape == (16, 24, 3)


def test_errors_exit_codes(scene_file, tmp_path, capsys):
    path, _ = scene_file
    assert run_render(parse([tmp_path / "missing.ply", "--orbit", 1, "--out", tmp_path])) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err
    bad = tmp_path / "cams.json"
    bad.write_text("[{")
    assert run_render(parse([path, "--cameras", bad, "--out", tmp_path / "x"])) == 1
    assert "cams.json" in capsys.readouterr().err
    assert run_render(parse([path, "--orbit", 1, "--background", "1,2", "--out", tmp_path])) == 2
    assert run_render(parse([path, "--orbit", 0, "--out", tmp_path])) == 2
    with pytest.raises(SystemExit):  # --cameras and --orbit are exclusive (argparse: exit 2)
        parse([path, "--orbit", 1, "--cameras", bad, "--out", tmp_path])


def test_write_png_round_trip(tmp_path):
    img = np.random.default_rng(0).uniform(-0.1, 1.1, (5, 7, 3))
    write_png(tmp_path / "a.png", img)
    np.testing.assert_array_equal(read_png(tmp_path / "a.png"),
                                  np.clip(np.rint(img * 255), 0, 255).astype(np.uint8))
