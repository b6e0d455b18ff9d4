"""Every output is atomic and durable: a failing write leaves nothing, fsync runs before the
rename (file) and after it (folder), and every writer goes through that one helper."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from ghap_jax import cameras as C
from ghap_jax.io import write_scene
from ghap_jax.io._common import atomic_output
from ghap_jax.io.png import png_bytes, write_npy, write_png
from ghap_jax.scene import Scene


def _tiny_scene(n: int = 5) -> Scene:
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    return Scene(rng.normal(size=(n, 3)).astype(np.float32),
                 np.full((n, 3), -2.0, np.float32), quats, np.zeros(n, np.float32),
                 rng.normal(size=(n, 3)).astype(np.float32), np.zeros((n, 0, 3), np.float32))


def _rig() -> C.CameraSet:
    cams = tuple(C.make_camera(np.eye(3), [0.0, 0.0, 4.0 + i], 50.0, 50.0, 64, 48)
                 for i in range(2))
    return C.CameraSet(cams, ("a", "b"))


@pytest.fixture
def fsyncs(monkeypatch):
    """Record (path, kind) of every fsync; kind is "file" or "dir"."""
    calls: list[tuple[str, str]] = []
    real_fsync = os.fsync

    def recording_fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}")
        calls.append((target, "dir" if os.path.isdir(target) else "file"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    return calls


def _check_durable(calls, outputs: list[Path]) -> None:
    """Each output's data was fsynced (as its temporary name) and then its folder."""
    for out in outputs:
        tmp_syncs = [i for i, (p, kind) in enumerate(calls)
                     if kind == "file" and Path(p).name.startswith(f".{out.name}.")]
        dir_syncs = [i for i, (p, kind) in enumerate(calls)
                     if kind == "dir" and Path(p) == out.parent.resolve()]
        assert tmp_syncs, f"{out.name}: its data was never fsynced"
        assert any(d > tmp_syncs[0] for d in dir_syncs), f"{out.name}: folder not fsynced"


# kind -> (write into a folder, the names it writes)
WRITERS = {
    "ply": (lambda d: write_scene(_tiny_scene(), d / "s.ply"), ["s.ply"]),
    "splat": (lambda d: write_scene(_tiny_scene(), d / "s.splat"), ["s.splat"]),
    "spz": (lambda d: write_scene(_tiny_scene(), d / "s.spz"), ["s.spz"]),
    "png": (lambda d: write_png(d / "i.png", np.full((4, 5, 3), 0.5)), ["i.png"]),
    "npy": (lambda d: write_npy(d / "i.npy", np.ones((4, 5, 3), np.float32)), ["i.npy"]),
    "inria_cameras": (lambda d: C.save_inria_cameras(d / "cameras.json", _rig()),
                      ["cameras.json"]),
    "colmap_text": (lambda d: C.save_colmap_text(d, _rig()),
                    ["cameras.txt", "images.txt", "points3D.txt"]),
    "colmap_binary": (lambda d: C.save_colmap_binary(d, _rig()),
                      ["cameras.bin", "images.bin", "points3D.bin"]),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_every_writer_fsyncs_file_then_folder(kind, tmp_path, fsyncs):
    write, names = WRITERS[kind]
    write(tmp_path)
    outputs = [tmp_path / name for name in names]
    assert all(p.is_file() and p.stat().st_size > 0 for p in outputs)
    _check_durable(fsyncs, outputs)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_failing_write_leaves_nothing_and_keeps_the_old_file(kind, tmp_path, monkeypatch):
    """The replace step fails (as a full disk or a crash would): no output, no temp file,
    and a file already at the destination keeps its old bytes."""
    write, _ = WRITERS[kind]
    write(tmp_path)  # put "user data" at every destination first
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space"):
        write(tmp_path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before

    fresh = tmp_path / "fresh"
    fresh.mkdir()
    with pytest.raises(OSError, match="No space"):
        write(fresh)
    assert list(fresh.iterdir()) == []


def test_block_error_removes_temporary_and_skips_fsync(tmp_path, fsyncs):
    with pytest.raises(RuntimeError):
        with atomic_output(tmp_path / "x.bin") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("encoder failed")
    assert list(tmp_path.iterdir()) == [] and fsyncs == []


def test_png_decodes_to_the_image(tmp_path):
    """Independent decoder: zlib-inflate the IDAT and strip the per-row filter bytes."""
    rng = np.random.default_rng(1)
    image = rng.uniform(0, 1, (7, 9, 3))
    data = png_bytes(image)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    idat_len = struct.unpack(">I", data[33:37])[0]
    assert data[37:41] == b"IDAT"
    rows = np.frombuffer(zlib.decompress(data[41:41 + idat_len]), np.uint8).reshape(7, 1 + 27)
    assert (width, height) == (9, 7) and not rows[:, 0].any()
    np.testing.assert_array_equal(rows[:, 1:].reshape(7, 9, 3), np.round(image * 255))
    with pytest.raises(ValueError, match="H, W, 3"):
        png_bytes(np.zeros((4, 4)))


def test_render_command_outputs_are_durable(tmp_path, fsyncs):
    """`ghap-jax render --save-float` writes its PNG and NPY through the atomic helper."""
    from ghap_jax.cli import main

    scene_path = tmp_path / "s.ply"
    write_scene(_tiny_scene(), scene_path)
    out = tmp_path / "renders"
    assert main(["render", str(scene_path), "--orbit", "1", "--width", "16", "--out", str(out),
                 "--save-float"]) == 0
    outputs = sorted(out.iterdir())
    assert [p.suffix for p in outputs] == [".npy", ".png"]
    _check_durable(fsyncs, outputs)
    np.testing.assert_array_equal(np.load(outputs[0]).shape, (16, 16, 3))
