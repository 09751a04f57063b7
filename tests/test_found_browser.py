"""``find``'s index.html in a real browser: Debian's headless Chromium, driven by selenium through
Debian's chromedriver (``apt-get install chromium chromium-driver``; .ci/run installs them). The
page loads from the file, offline, every picture decodes, one per photo, and nothing is logged to
the console."""

from __future__ import annotations

import shutil
import tempfile

import pytest

webdriver = pytest.importorskip("selenium.webdriver")  # the dev extra

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = [
    pytest.mark.skipif(
        CHROMIUM is None or CHROMEDRIVER is None,
        reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)",
    ),
    pytest.mark.slow,  # a browser and a find run
]
# the flags that work on these machines as root, with no network (Chromium's own connections off)
FLAGS = (
    "--headless --no-sandbox --disable-gpu --disable-quic --no-first-run "
    "--disable-background-networking --disable-component-update --disable-sync"
).split()


@pytest.fixture(scope="module")
def browser():
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="chromium-profile-")
    options.add_argument(f"--user-data-dir={profile}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _pictures(driver) -> list:
    return driver.execute_script(
        "return [...document.images].map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])"
    )


def test_the_page_loads_every_picture_and_logs_nothing(found, browser):
    _, photos, out, code = found
    assert code == 0
    browser.get((out / "index.html").as_uri())
    assert browser.execute_script("return document.readyState") == "complete"
    pictures = _pictures(browser)
    assert len(pictures) == len(list(photos.iterdir())) == 2
    assert all(done and width > 0 for _, done, width in pictures), pictures
    table = browser.find_element("css selector", "table").text
    assert "astronaut" in table and "coffee" in table
    assert browser.get_log("browser") == []  # no console error, no failed load


def test_a_missing_picture_is_seen(found, browser, tmp_path):
    """The check above can fail: the same page with one picture gone shows a picture of width 0
    and a failed load in the console."""
    _, _, out, _ = found
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    first = sorted((copy / "pictures").iterdir())[0]
    first.unlink()
    browser.get((copy / "index.html").as_uri())
    widths = [width for _, _, width in _pictures(browser)]
    assert sorted(widths)[0] == 0 and sorted(widths)[1] > 0
    assert any(first.name in entry["message"] for entry in browser.get_log("browser"))
