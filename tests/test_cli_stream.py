"""`ghap-jax reduce --stream`: same file as in memory, same report, exit codes, no partial files."""

import json

import numpy as np
import plyfile
import pytest
from conftest import DONUT

from ghap_jax import cli, stream
from ghap_jax.io import read_scene


def run(*argv):
    return cli.main([str(a) for a in argv])


def test_streamed_equals_in_memory_and_reports_the_same(tmp_path, capsys):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    assert run("reduce", DONUT, a, "--ratio", 0.1, "--cost", "kl", "--stream", "--json") == 0
    streamed = json.loads(capsys.readouterr().out)
    assert run("reduce", DONUT, b, "--ratio", 0.1, "--cost", "kl", "--no-stream", "--json") == 0
    memory = json.loads(capsys.readouterr().out)
    assert streamed["streamed"] is True and memory["streamed"] is False
    assert a.read_bytes() == b.read_bytes()
    assert set(streamed) == set(memory)
    for key in ("input_count", "output_count", "iterations_mean", "reseeded", "depth", "blocks"):
        assert streamed[key] == memory[key]
    assert streamed["output_count"] == 4_562
    assert {"partition", "solve", "assemble"} <= set(streamed["reduce_seconds"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply", "b.ply"]


def test_human_output_says_streamed(tmp_path, capsys):
    assert run("reduce", DONUT, tmp_path / "o.ply", "--count", 1_000, "--stream") == 0
    assert "45,624 -> 1,000 Gaussians" in capsys.readouterr().out


def test_automatic_streaming_above_the_memory_fraction(tmp_path, capsys, monkeypatch):
    assert run("reduce", DONUT, tmp_path / "small.ply", "--ratio", 0.1, "--json") == 0
    assert json.loads(capsys.readouterr().out)["streamed"] is False  # 3 MB: in memory
    monkeypatch.setattr(cli, "AUTO_STREAM_MEMORY_FRACTION", 0.0)
    assert run("reduce", DONUT, tmp_path / "auto.ply", "--ratio", 0.1, "--json") == 0
    assert json.loads(capsys.readouterr().out)["streamed"] is True
    assert run("reduce", DONUT, tmp_path / "off.ply", "--ratio", 0.1, "--json",
               "--no-stream") == 0
    assert json.loads(capsys.readouterr().out)["streamed"] is False
    assert run("reduce", DONUT, tmp_path / "o.spz", "--ratio", 0.1, "--json") == 0
    assert json.loads(capsys.readouterr().out)["streamed"] is False  # .spz out: memory
    assert (tmp_path / "auto.ply").read_bytes() == (tmp_path / "small.ply").read_bytes()


def test_non_ply_output_falls_back_to_memory(tmp_path, capsys):
    out = tmp_path / "o.splat"
    assert run("reduce", DONUT, out, "--ratio", 0.1, "--stream") == 0
    assert "read into memory" in capsys.readouterr().out
    assert read_scene(out).count == 4_562


def _nan_ply(path):
    data = plyfile.PlyData.read(str(DONUT))["vertex"].data[:300].copy()
    data["y"][17] = np.nan
    plyfile.PlyData([plyfile.PlyElement.describe(data, "vertex")]).write(str(path))


def _truncated_ply(path):
    raw = DONUT.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])


@pytest.mark.parametrize("make_input,extra,code,message", [
    (None, ["--ratio", "0.1"], 1, "no such file"),
    (_truncated_ply, ["--ratio", "0.1"], 1, "truncated"),
    (_nan_ply, ["--ratio", "0.1"], 1, "NaN or infinite means"),
    ("donut", ["--count", "45625"], 2, "count must be between 1 and"),
    ("donut", ["--ratio", "0.00001"], 2, "keeps none"),
    ("donut", ["--ratio", "0.1", "--method", "random"], 2, "--stream applies to --method ghap"),
])
def test_errors_exit_codes_and_no_output(tmp_path, capsys, make_input, extra, code, message):
    if make_input == "donut":
        src = DONUT
    else:
        src = tmp_path / "in.ply"
        if make_input is not None:
            make_input(src)
    out = tmp_path / "out.ply"
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run("reduce", src, out, "--stream", *extra) == code
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_drop_reports_the_count(tmp_path, capsys):
    src = tmp_path / "nan.ply"
    _nan_ply(src)
    assert run("reduce", src, tmp_path / "o.ply", "--count", 30, "--stream",
               "--on-invalid", "drop", "--json") == 0
    captured = capsys.readouterr()
    assert "dropped 1 Gaussians" in captured.err
    assert json.loads(captured.out)["input_count"] == 299


def test_interrupt_leaves_no_output(tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
        yield  # a generator, like the real one

    monkeypatch.setattr(stream, "reduced_batches", interrupted)
    existing = tmp_path / "keep.ply"
    existing.write_bytes(b"precious")
    assert run("reduce", DONUT, tmp_path / "out.ply", "--ratio", 0.1, "--stream") == 130
    assert run("reduce", DONUT, existing, "--ratio", 0.1, "--stream", "--force") == 130
    assert "no output written" in capsys.readouterr().err
    assert existing.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.ply"]
