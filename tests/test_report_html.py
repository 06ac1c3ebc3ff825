"""The report page in headless Chromium: the table and figures render offline and sorting works.

The browser is Debian's ``chromium`` driven by ``chromium-driver`` through selenium; the session fixture
installs both with apt when they are missing (CI starts from a clean machine as root). Set
``OFFENC_BENCH_SCREENSHOT=PATH`` to keep the screenshot (the README's docs/report-page.png is one).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from report_synthetic import write_matrix

from offenc_bench.report.build import Settings, build_report

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--host-resolver-rules=MAP * ~NOTFOUND",
)  # no name resolves: offline


@pytest.fixture(scope="session")
def chromium() -> tuple[Path, Path]:
    """Chromium and its driver: installed by ``.ci/run`` in CI (tests install nothing); elsewhere this test
    fails with the command that installs them, rather than passing without having looked at the page."""
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.fail("headless Chromium is missing: run `apt-get install -y --no-install-recommends chromium "
                    "chromium-driver` as root (Debian; `.ci/run` does this), then rerun the tests")
    return CHROMIUM, CHROMEDRIVER


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    """A report over 3 encoders x 3 heads x 3 seeds with probes and schema-2 records."""
    root = tmp_path_factory.mktemp("html")
    write_matrix(root / "runs", episodes=150, schema=2, with_probe=True)
    # Threshold -25: some entries reach it and some never do, so the column has missing values.
    build_report([root / "runs"], root / "report", settings=Settings(resamples=300, threshold=-25.0))
    return root / "report" / "index.html"


@pytest.fixture(scope="module")
def browser(chromium, tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, driver = chromium
    options = webdriver.ChromeOptions()
    options.binary_location = str(binary)
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    options.add_argument("--window-size=1440,1000")
    session = webdriver.Chrome(service=Service(str(driver)), options=options)
    yield session
    session.quit()


def column_texts(browser, title: str) -> list[str]:
    titles = [
        th.text.strip().rstrip(" ▲▼") for th in browser.find_elements("css selector", "#leaderboard thead th")
    ]
    index = titles.index(title)
    return [
        row.find_elements("tag name", "td")[index].text
        for row in browser.find_elements("css selector", "#leaderboard tbody tr")
    ]


def header(browser, title: str):
    for th in browser.find_elements("css selector", "#leaderboard thead th"):
        if th.text.strip().rstrip(" ▲▼") == title:
            return th
    raise AssertionError(f"no column {title!r}")


def test_page_uses_no_url(page):
    text = page.read_text()
    assert "http://" not in text and "https://" not in text and "//cdn" not in text
    assert "<script src" not in text and "<link" not in text


def test_page_renders_table_and_figures_and_sorts(browser, page, tmp_path):
    browser.get(page.as_uri())
    rows = json.loads((page.parent / "leaderboard.json").read_text())["rows"]
    assert len(browser.find_elements("css selector", "#leaderboard tbody tr")) == len(rows) == 9
    pairs = list(zip(column_texts(browser, "encoder"), column_texts(browser, "head"), strict=True))
    assert pairs == [(r["encoder"], r["head"]) for r in rows]  # best paper-view reward first
    titles = [th.text.strip() for th in browser.find_elements("css selector", "#leaderboard thead th")]
    assert "driving score IQM [95% CI]" in titles and "probe R^2 fmap" in titles

    images = browser.find_elements("css selector", "figure img")
    assert len(images) == len(list((page.parent / "figures").glob("*.svg"))) == 8
    for image in images:
        loaded = browser.execute_script("return arguments[0].complete && arguments[0].naturalWidth", image)
        assert loaded and loaded > 100, image.get_attribute("alt")
        assert image.size["width"] > 100 and image.size["height"] > 100, image.get_attribute("alt")
    resources = browser.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert [r for r in resources if not r.startswith("data:")] == []

    # Sorting: click "steps" -> ascending, again -> descending; numbers sort as numbers.
    steps = sorted(r["steps"] for r in rows)
    header(browser, "steps").click()
    assert column_texts(browser, "steps") == [f"{v:.1f}" for v in steps]
    assert header(browser, "steps").get_attribute("aria-sort") == "ascending"
    header(browser, "steps").click()
    assert column_texts(browser, "steps") == [f"{v:.1f}" for v in reversed(steps)]
    header(browser, "encoder").click()
    assert column_texts(browser, "encoder") == sorted(r["encoder"] for r in rows)
    header(browser, "reward").click()
    header(browser, "reward").click()
    assert column_texts(browser, "reward") == [f"{r['reward']:.2f}" for r in rows]  # descending = as written
    # Missing values ("never" reached the threshold) sort last in both directions.
    title = "episodes to reward >= -25"
    reached = sorted(r["episodes_to_threshold"] for r in rows if r["episodes_to_threshold"] is not None)
    never = sum(r["episodes_to_threshold"] is None for r in rows)
    assert reached and never
    header(browser, title).click()
    assert column_texts(browser, title) == [f"{v:.0f}" for v in reached] + ["never"] * never
    header(browser, title).click()
    assert column_texts(browser, title) == [f"{v:.0f}" for v in reversed(reached)] + ["never"] * never
    header(browser, "reward").click()
    header(browser, "reward").click()  # back to the written order for the screenshot

    screenshot = Path(os.environ.get("OFFENC_BENCH_SCREENSHOT", tmp_path / "report-page.png"))
    browser.execute_script("window.scrollTo(0, 0)")
    assert browser.save_screenshot(str(screenshot))
    import matplotlib.image

    pixels = matplotlib.image.imread(screenshot)
    assert pixels.shape[0] >= 800 and pixels.shape[1] >= 1400
    # Not a blank page: many distinct colours (text, table stripes, plot lines).
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1])[:, :3], axis=0)) > 50
