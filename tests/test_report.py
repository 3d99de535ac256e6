"""report.html: self-contained, and rendered by a real headless browser where one is installed."""

import base64
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from burstdepth.report import write_report


@pytest.fixture()
def report(tmp_path):
    rng = np.random.default_rng(0)
    figures = [("noise", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)),
               ("grey ramp", np.tile(np.arange(160, dtype=np.uint8), (120, 1))),
               ("16-bit red", np.dstack([np.zeros((120, 160), np.uint16)] * 2 + [np.full((120, 160), 60000, np.uint16)]))]
    return write_report(tmp_path, figures, {"track": 0.25, "refine": 4.5}, {"frames": "3 of 160x120", "note": "<&>"})


def test_the_report_embeds_every_image_and_needs_nothing_else(report):
    text = report.read_text()
    sources = re.findall(r'<img alt="[^"]*" src="([^"]+)"', text)
    assert len(sources) == 3 and all(src.startswith("data:image/png;base64,") for src in sources)
    decoded = [cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), cv2.IMREAD_UNCHANGED)
               for src in sources]
    assert [d.shape[:2] for d in decoded] == [(120, 160)] * 3 and decoded[2].dtype == np.uint8
    assert "http" not in text and "&lt;&amp;&gt;" in text  # nothing fetched; text escaped
    assert "4.75" in text  # the total time


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_a_headless_browser_renders_the_images(report, tmp_path):
    shot = tmp_path / "shot.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                    "--window-size=1000,900", report.as_uri()], check=True, capture_output=True, timeout=120)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (900, 1000)
    red = (image[..., 2] > 200) & (image[..., 1] < 60) & (image[..., 0] < 60)  # the 16-bit red figure
    assert red.sum() > 0.5 * 400 * 300  # drawn at 400 px wide
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 5000  # the noise figure's many colours
