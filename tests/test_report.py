"""The HTML report: scores against a NumPy restatement, the heat map's palette by hand, and
the file itself opened in headless Chromium (images present, decoded, not blank; no network
references)."""

from __future__ import annotations

import base64
import html
import io
import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from ghap_jax import splat
from ghap_jax.demo import procedural_scene
from ghap_jax.io import write_scene
from ghap_jax.report import (_HEAT, PLOT_MISSING, ReportConfig, Rig, build_report, heat_map,
                             report_html, rig_cameras, write_report)
from ghap_jax.scene import take

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]
# Two families at one image size, so each scene compiles its renderer once (the default
# rigs also differ in size).
RIGS = (Rig("wide", 2, 48, 36, 60.0, 0, 1.1), Rig("close", 1, 48, 36, 40.0, 1, 0.5))
CONFIG = ReportConfig(rigs=RIGS, lpips=False)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 400-Gaussian procedural reference, every 2nd of its Gaussians, and the reference
    with a colour cast (the same count: it shares the reference's compiled renderer)."""
    folder = tmp_path_factory.mktemp("report")
    full = procedural_scene(400, seed=3)
    paths = {"full": folder / "full.ply", "half": folder / "half.ply",
             "tinted": folder / "tinted.ply"}
    write_scene(full, paths["full"])
    write_scene(take(full, np.arange(0, full.count, 2)), paths["half"])
    write_scene(_tinted(full), paths["tinted"])
    return full, paths


def _tinted(scene):
    return scene.replace(sh_dc=np.asarray(scene.sh_dc) + np.float32([0.1, 0.0, -0.1]))


@pytest.fixture(scope="module")
def report(files):
    _, paths = files
    return build_report([paths["half"], paths["tinted"]], paths["full"], CONFIG)


def _decode(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64) / 255.0


def test_heat_map_follows_the_palette_by_hand():
    top = 0.2
    diff = np.array([[0.0, top, 10 * top, top / 8]])  # 1/8 of the way: half-way to stop 1
    got = heat_map(diff, top)
    np.testing.assert_allclose(got[0, 0], [0, 0, 0])
    np.testing.assert_allclose(got[0, 1], _HEAT[-1])
    np.testing.assert_allclose(got[0, 2], _HEAT[-1])  # saturates
    np.testing.assert_allclose(got[0, 3], 0.5 * (_HEAT[0] + _HEAT[1]))
    lum = heat_map(np.linspace(0, top, 50)[None], top)[0] @ [0.2126, 0.7152, 0.0722]
    assert np.all(np.diff(lum) >= 0)


def test_scores_match_a_numpy_restatement(files, report):
    """Each view's PSNR is 10 log10(1 / MSE) of the two renders, recomputed here from
    splat.render; its images decode to those renders (8-bit) and its heat map to the
    palette of their largest channel difference."""
    full, paths = files
    subset = take(full, np.arange(0, full.count, 2))
    scene_result = report.scenes[0]
    assert scene_result.count == subset.count and scene_result.path == str(paths["half"])
    assert [v.name for v in scene_result.views] == ["wide_0", "wide_1", "close_0"]
    views = iter(scene_result.views)
    for rig in RIGS:
        for camera in rig_cameras(full, rig).cameras:
            view = next(views)
            a = np.asarray(splat.render(full, camera).image, np.float64)
            b = np.asarray(splat.render(subset, camera).image, np.float64)
            assert view.psnr == pytest.approx(10 * np.log10(1 / np.mean((a - b) ** 2)),
                                              abs=1e-3)
            assert 0 < view.ssim < 1 and view.lpips is None
            assert _decode(view.full_png).shape == (rig.height, rig.width, 3)
            np.testing.assert_allclose(_decode(view.full_png), a, atol=0.5 / 255 + 1e-6)
            np.testing.assert_allclose(_decode(view.reduced_png), b, atol=0.5 / 255 + 1e-6)
            np.testing.assert_allclose(_decode(view.heat_png),
                                       heat_map(np.abs(a - b).max(-1), CONFIG.heat_max),
                                       atol=1.5 / 255)
    # A small colour cast is closer to the full scene than dropping half of it.
    assert report.scenes[1].mean("psnr") > report.scenes[0].mean("psnr")


def test_the_full_scene_against_itself(files):
    _, paths = files
    same = build_report([paths["full"]], paths["full"],
                        ReportConfig(rigs=RIGS[1:], lpips=False))
    view = same.scenes[0].views[0]
    assert view.psnr == np.inf and view.ssim == pytest.approx(1.0)
    assert not _decode(view.heat_png).any()
    text = report_html(same)
    assert "&infin;" in text and "needs two or more" in text


def test_html_is_self_contained_and_lists_settings(report, files):
    _, paths = files
    text = report_html(report)
    assert "http://" not in text and "https://" not in text
    sources = re.findall(r"""(?:src|href)\s*=\s*["']?([^"'\s>]+)""", text)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in text and "url(" not in text and "@import" not in text
    for png in re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", text):
        assert base64.b64decode(png)[:8] == b"\x89PNG\r\n\x1a\n"
    for needle in (str(paths["full"]), str(paths["half"]), str(paths["tinted"]),
                   "400 Gaussians", "48 x 36 px, field of view 60", "field of view 40",
                   "jaxlib", "LPIPS switched off"):
        assert needle in text
    assert text.count("<img") == 3 * 3 * 2 + 1  # three views of two scenes, and the plot


def test_without_matplotlib_the_report_says_so(report, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    text = report_html(report)
    assert html.escape(PLOT_MISSING) in text and text.count("<img") == 3 * 3 * 2


# Added to a copy of the report for the test only: records each image's decoded size and
# its place on the page into the DOM that --dump-dom prints.
_PROBE = """<script>window.addEventListener("load", () => {
  const out = [...document.images].map(i => { const r = i.getBoundingClientRect();
    return [i.naturalWidth, i.naturalHeight, r.left, r.top, r.width, r.height]; });
  const pre = document.createElement("pre"); pre.id = "probe";
  pre.textContent = JSON.stringify(out); document.body.appendChild(pre); });</script>"""


def _chromium(*args: str, user_data) -> str:
    if not shutil.which(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium (.ci/run does this)")
    run = subprocess.run([CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={user_data}", *args],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def test_chromium_shows_every_image(report, tmp_path):
    page = tmp_path / "report.html"
    write_report(report, page)
    probed = tmp_path / "probed.html"
    probed.write_text(page.read_text().replace("</body>", _PROBE + "</body>"))
    # Both runs share one window, so the boxes measured in the first are where the second
    # draws: with Chromium's default window the page laid out narrower than the screenshot's
    # and a CI run looked for an image in the wrong place. The virtual-time budget lets every
    # image decode before the capture.
    window = ("--window-size=1000,3000", "--virtual-time-budget=10000")
    dom = _chromium("--dump-dom", *window, probed.as_uri(), user_data=tmp_path / "profile1")
    boxes = json.loads(re.search(r'<pre id="probe">(.*?)</pre>', dom, re.S).group(1))
    expected = [(48, 36)] * 9
    sizes = [(w, h) for w, h, *_ in boxes]
    assert len(boxes) == 19 and sizes[1:] == expected * 2 and min(sizes[0]) > 100  # plot
    assert max(top + h for *_, top, _, h in boxes) < 3000  # every image inside the window

    shot = tmp_path / "shot.png"
    _chromium(f"--screenshot={shot}", *window, probed.as_uri(), user_data=tmp_path / "profile2")
    pixels = np.asarray(Image.open(shot).convert("RGB"), np.float64)
    scale = pixels.shape[1] / 1000  # device pixels per CSS pixel
    for w, h, left, top, bw, bh in boxes:
        assert bw >= w and bh >= h  # laid out at (at least) natural size
        crop = pixels[int((top + 2) * scale):int((top + bh - 2) * scale),
                      int((left + 2) * scale):int((left + bw - 2) * scale)]
        assert crop.size and crop.std() > 5.0, f"blank image at ({left}, {top})"
