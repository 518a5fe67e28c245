"""The viewer in a real browser: headless Chromium driven by Selenium through the system
chromedriver (nothing is downloaded). Skips where viser, selenium, Chromium or its driver
is missing (``apt-get install chromium chromium-driver``; ``.ci/run`` installs them).

With ``ENDOSFM3D_DOC_IMAGES=docs/images`` the live test also writes the README's
screenshot, ``viewer.png``, and the reconstruction's ``preview.png`` (``make doc-images``).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from urllib.parse import urlparse

import cv2
import numpy as np
import pytest
from PIL import Image

pytest.importorskip("viser", reason='the viewer needs viser: pip install -e ".[viewer]"')
webdriver = pytest.importorskip(
    "selenium.webdriver", reason='browser tests need selenium: pip install -e ".[dev]"'
)
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402

from endosfm3d.view import export_html, serve  # noqa: E402
from endosfm3d.viewer.folders import frustum_segments  # noqa: E402

CHROMIUM = next(
    filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None
)
CHROMEDRIVER = shutil.which("chromedriver")
if CHROMIUM is None or CHROMEDRIVER is None:
    pytest.skip(
        "no Chromium and chromedriver on PATH (apt-get install chromium chromium-driver)",
        allow_module_level=True,
    )

BUDGET = 20_000
# headless, no sandbox as root, software WebGL, and none of Chromium's own network traffic
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1400,1000",
)


@pytest.fixture
def browser(tmp_path, monkeypatch):
    # Selenium Manager must not look for (or download) a driver or a browser
    monkeypatch.setenv("SE_OFFLINE", "true")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path / 'chromium-profile'}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def _wait(condition, timeout: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class Console:
    """The page's console messages so far (Chromium hands each one out once)."""

    def __init__(self, driver):
        self.driver, self.entries = driver, []

    def messages(self) -> list[str]:
        self.entries += self.driver.get_log("browser")
        return [e["message"] for e in self.entries]

    def errors(self) -> list[str]:
        """Messages at error level (JavaScript exceptions included)."""
        self.messages()
        return [e["message"] for e in self.entries if e["level"] == "SEVERE"]


def _screenshot(driver) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(driver.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)


def _remote_requests(driver, local_hosts: set[str]) -> tuple[list[str], list[str]]:
    """(every http(s)/ws(s) URL the page requested, those that left this machine)."""
    urls = []
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            urls.append(message["params"]["request"]["url"])
        elif message["method"] == "Network.webSocketCreated":
            urls.append(message["params"]["url"])
    fetched = [u for u in urls if urlparse(u).scheme in ("http", "https", "ws", "wss")]
    return fetched, [u for u in fetched if urlparse(u).hostname not in local_hosts]


def _palette_png(path: Path) -> None:
    """Rewrite a PNG with a 256-colour palette, to keep the README's pictures small."""
    Image.open(path).convert("RGB").quantize(256).save(path, optimize=True)


def _frame_slider(driver):
    label = driver.find_element(By.XPATH, "//label[normalize-space()='frame']")
    return driver.find_element(
        By.CSS_SELECTOR, f'[id="{label.get_attribute("for")}"] [role=slider]'
    )


def test_the_viewer_loads_offline_and_the_frame_slider_moves_the_highlighted_camera(
    synthetic_reconstruction, browser, capsys
):
    _, folder = synthetic_reconstruction
    started = time.monotonic()
    viewer = serve(folder, port=0, block=False, max_points=BUDGET)
    try:
        assert viewer.server.get_host() == "127.0.0.1"
        assert f"endosfm3d viewer of {folder}: {viewer.url}" in capsys.readouterr().out
        recon = viewer.recon
        browser.get(viewer.url)
        client = _wait(
            lambda: next(iter(viewer.server.get_clients().values()), None), what="a client"
        )
        slider = _wait(
            lambda: browser.find_elements(By.XPATH, "//label[normalize-space()='frame']")
        )
        slider = _frame_slider(browser)
        assert slider.get_attribute("aria-valuenow") == "0"

        # the point cloud the page received: the budget, drawn by the browser's WebGL
        assert len(recon.points) > BUDGET and viewer.cloud.points.shape == (BUDGET, 3)
        render = client.get_render(240, 320, transport_format="png", timeout=60)
        cloud_colours = np.unique(recon.colours // 16, axis=0)
        rendered = np.unique(render[..., :3].reshape(-1, 3) // 16, axis=0)
        shared = {tuple(c) for c in cloud_colours} & {tuple(c) for c in rendered}
        assert len(shared) > 20, "the render shows the cloud's colours"

        # three steps of the slider in the page move the highlighted camera to frame 3
        slider.click()
        for _ in range(3):
            slider.send_keys(Keys.ARROW_RIGHT)
        _wait(lambda: viewer.frame == 3, 20, "the server to follow the slider")
        assert _frame_slider(browser).get_attribute("aria-valuenow") == "3"
        assert np.allclose(viewer.current.position, recon.c2w[3, :3, 3], atol=1e-6)
        expected = frustum_segments(recon.K[3], recon.image_size, viewer.frustum_depth)
        assert np.allclose(viewer.current_frustum.points, expected, atol=1e-5)
        # the zoom: frame 3's frustum is not frame 0's
        first = frustum_segments(recon.K[0], recon.image_size, viewer.frustum_depth)
        assert not np.allclose(viewer.current_frustum.points, first, atol=1e-4)
        assert "frame **3**" in viewer.frame_info.content

        errors = Console(browser).errors()
        assert not errors, errors
        fetched, remote = _remote_requests(browser, {"127.0.0.1"})
        assert fetched and not remote, remote

        doc_images = os.environ.get("ENDOSFM3D_DOC_IMAGES")
        if doc_images:
            for button in browser.find_elements(
                By.CSS_SELECTOR, ".mantine-Notification-closeButton"
            ):
                button.click()
            time.sleep(1.0)
            browser.save_screenshot(str(Path(doc_images) / "viewer.png"))
            shutil.copyfile(folder / "preview.png", Path(doc_images) / "preview.png")
            for name in ("viewer.png", "preview.png"):
                _palette_png(Path(doc_images) / name)
    finally:
        viewer.stop()
    print(f"browser test: {time.monotonic() - started:.1f} s")


def test_the_exported_html_opens_from_disk_without_errors_or_downloads(
    synthetic_reconstruction, browser, tmp_path
):
    _, folder = synthetic_reconstruction
    page = export_html(folder, tmp_path / "scene.html", max_points=5_000)
    console = Console(browser)
    browser.get(page.as_uri())
    _wait(
        lambda: any("Embedded data loaded!" in m for m in console.messages()),
        what="the client to load the embedded recording",
    )
    # the recording plays (12 frames at 5 per second): the highlighted camera moves in the
    # scene, above the playback bar (the bottom 80 rows, whose clock moves anyway)
    time.sleep(1.0)
    before = _screenshot(browser)[:-80]
    time.sleep(0.7)
    changed = (np.abs(_screenshot(browser)[:-80].astype(int) - before).max(2) > 30).sum()
    assert changed > 50, f"{changed} scene pixels changed in 0.7 s of playback"
    errors = console.errors()
    assert not errors, errors
    fetched, _ = _remote_requests(browser, set())
    assert not fetched, f"the page requested {fetched}"
