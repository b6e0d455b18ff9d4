"""`ghap-jax report` end to end (tiny scenes, two rigs, LPIPS on) and its refusals."""

from __future__ import annotations

import re

import numpy as np
import pytest

from ghap_jax.cli import main
from ghap_jax.demo import procedural_scene
from ghap_jax.io import write_scene
from ghap_jax.scene import take


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli_report")
    full = procedural_scene(300, seed=5)
    paths = [folder / "full.ply", folder / "half.ply", folder / "tinted.ply"]
    write_scene(full, paths[0])
    write_scene(take(full, np.arange(0, full.count, 2)), paths[1])
    write_scene(full.replace(sh_dc=np.asarray(full.sh_dc) + np.float32(0.1)), paths[2])
    return paths


def test_report_end_to_end(scenes, tmp_path, capsys):
    full, half, tinted = scenes
    out = tmp_path / "report.html"
    code = main(["report", str(half), "--reference", str(full), str(tinted), str(out),
                 "--views", "1", "--width", "44"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    text = out.read_text()
    assert text.count("<img") == 2 * 2 * 3 + 1 and "https://" not in text
    # Per-view LPIPS values in the table (the 44 x 33 and 35 x 35 views are large enough).
    rows = re.findall(r"<tr><td class='l'>(wide_0|close_0)</td><td>([\d.]+)</td><td>([\d.]+)"
                      r"</td><td>([\d.]+)</td></tr>", text)
    assert len(rows) == 4 and all(0 < float(r[3]) < 1 for r in rows)
    assert f"{half}: 150 Gaussians, mean PSNR" in printed.out and "LPIPS" in printed.out
    assert list(tmp_path.iterdir()) == [out]


@pytest.mark.parametrize("make_args,message", [
    (lambda s, t: [str(s[1]), "--reference", str(s[0]), str(t / "r.txt")], "must end in .html"),
    (lambda s, t: [str(s[1]), "--reference", str(s[0])], "then OUT.html"),
    (lambda s, t: [str(s[1]), "--reference", str(s[0]), str(t / "no" / "r.html")],
     "does not exist"),
    (lambda s, t: [str(s[1]), "--reference", str(s[0]), str(t)], "must end in .html"),
])
def test_usage_errors_exit_2_and_write_nothing(scenes, tmp_path, capsys, make_args, message):
    assert main(["report", *make_args(scenes, tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_existing_output_needs_force(scenes, tmp_path, capsys):
    out = tmp_path / "r.html"
    out.write_text("user data")
    assert main(["report", str(scenes[1]), "--reference", str(scenes[0]), str(out)]) == 2
    assert "exists (pass --force" in capsys.readouterr().err
    assert out.read_text() == "user data"


def test_unreadable_scene_exits_1_and_writes_nothing(scenes, tmp_path, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 99999\nend_header\n")
    out = tmp_path / "r.html"
    assert main(["report", str(bad), "--reference", str(scenes[0]), str(out),
                 "--views", "1", "--width", "40", "--no-lpips"]) == 1
    err = capsys.readouterr().err
    assert str(bad) in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.ply"]
