"""The exported batch program (warm starts): same Gaussians as the plain jit, loaded from
its file in a later call without exporting again, stale or broken files never used, and
the whole command line served by it in a second process."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax import export

from conftest import SH3, load
import ghap_jax as gj
from ghap_jax import programs
from ghap_jax.io import read_scene, write_scene
from ghap_jax.scene import take
from test_functional import CONFIG


@pytest.fixture(scope="module")
def small():
    return take(load(SH3), np.arange(2_000))


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """An export folder for this test only (JAX's own persistent cache stays off)."""
    where = tmp_path / programs.SUBDIR
    monkeypatch.setattr(programs, "export_dir", lambda: where)
    programs._load_or_export.cache_clear()
    yield where
    programs._load_or_export.cache_clear()


def _leaves(scene):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(scene)]


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(_leaves(a), _leaves(b), strict=True))


def test_exported_program_gives_the_plain_jits_gaussians_and_is_reused(small, folder,
                                                                        monkeypatch):
    with monkeypatch.context() as off:
        off.setattr(programs, "export_dir", lambda: None)  # JAX's cache off: plain jit
        plain, info = gj.reduce(small, ratio=0.1, config=CONFIG)
    assert not folder.exists()
    exported, info2 = gj.reduce(small, ratio=0.1, config=CONFIG)
    files = sorted(folder.glob("*.jax"))
    assert len(files) == 1 and _same(plain, exported)
    assert info2.objective == info.objective and info2.iterations_mean == info.iterations_mean

    # A later process: nothing in memory, the file is there; exporting again would fail.
    programs._load_or_export.cache_clear()

    def no_export(*_, **__):
        raise AssertionError("exported again instead of loading the file")

    monkeypatch.setattr(export, "export", no_export)
    loaded, _ = gj.reduce(small, ratio=0.1, config=dataclasses.replace(CONFIG, seed=0))
    assert _same(plain, loaded)


def _batch_args(small):
    """Arguments of a 4-block batch of 32 slots (shapes only matter)."""
    return (take(small, np.arange(128)), np.ones((4, 32), bool), np.full(4, 8, np.int32),
            np.zeros((4, 2), np.uint32), np.float32(0.0))


def test_a_broken_file_is_exported_again(small, folder):
    settings = CONFIG.solve_settings
    programs.batch_program(_batch_args(small), 8, settings)  # exports (compiles nothing)
    (file,) = folder.glob("*.jax")
    good = file.read_bytes()
    file.write_bytes(good[: len(good) // 3])  # e.g. a disk filled while writing
    programs._load_or_export.cache_clear()
    programs.batch_program(_batch_args(small), 8, settings)
    # written anew (its bytes differ run to run: they carry source locations), complete,
    # and no temporary file left beside it
    assert len(file.read_bytes()) > len(good) // 3 and list(folder.iterdir()) == [file]
    export.deserialize(bytearray(file.read_bytes()))


def test_an_unwritable_folder_falls_back_to_the_plain_jit(small, tmp_path, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(programs, "export_dir", lambda: blocker / programs.SUBDIR)
    programs._load_or_export.cache_clear()
    out, _ = gj.reduce(small, count=150, config=CONFIG)
    assert out.count == 150 and blocker.read_text() == "not a folder"
    programs._load_or_export.cache_clear()


def test_key_follows_shapes_settings_and_source(small, monkeypatch):
    args = _batch_args(small)
    settings = CONFIG.solve_settings
    key = programs.program_key(args, 8, settings)
    assert key == programs.program_key(args, 8, settings)
    assert key != programs.program_key(args, 16, settings)
    other = dataclasses.replace(CONFIG, opacity="nearest").solve_settings
    assert key != programs.program_key(args, 8, other)
    assert key != programs.program_key((take(small, np.arange(256)),) + args[1:], 8, settings)
    monkeypatch.setattr(programs, "_source_digest", lambda: "an edited solver")
    assert key != programs.program_key(args, 8, settings)


def test_export_dir_follows_jax_persistent_cache(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        assert programs.export_dir() == tmp_path / programs.SUBDIR
        jax.config.update("jax_compilation_cache_dir", None)
        assert programs.export_dir() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_second_command_line_process_loads_the_exported_program(small, tmp_path):
    """Two fresh `ghap-jax reduce` processes share a cache folder: the first writes the
    exported program, the second loads it and writes the same bytes."""
    scene = tmp_path / "in.ply"
    write_scene(small, scene)
    env = {**os.environ, "GHAP_JAX_CACHE": str(tmp_path / "cache")}
    outs = []
    for k in range(2):
        out = tmp_path / f"out{k}.ply"
        run = subprocess.run([sys.executable, "-m", "ghap_jax.cli", "reduce", str(scene),
                              str(out), "--ratio", "0.1", "--prune", "0"],  # one program
                             env=env, capture_output=True,
                             text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        outs.append(out.read_bytes())
        (file,) = (tmp_path / "cache" / programs.SUBDIR).glob("*.jax")
        if k == 0:
            written = file.stat().st_mtime_ns
    assert file.stat().st_mtime_ns == written  # loaded, not exported again
    assert outs[0] == outs[1] and read_scene(tmp_path / "out0.ply").count == 200
