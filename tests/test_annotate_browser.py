"""`vimex annotate` end to end in headless Chromium (Selenium), opened through the printed
address with its token: draw, save, reload, decide.

Needs Debian's ``chromium`` and ``chromium-driver`` (``apt-get install -y chromium
chromium-driver``) and ``pip install selenium``; without them this test fails, it does not skip.
Writes a screenshot of the page to the test's tmp dir; with ``VIMEX_UPDATE_DOCS=1`` also to
docs/annotate.png (the README's picture), so a plain test run leaves the checkout untouched.
"""

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_annotate_api import build_workspace, start
from vimex_jax.task import TaskDescription

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
DOCS = Path(__file__).parents[1] / "docs"


def _driver(profile: Path):
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.path.exists(p)]
    if missing:
        pytest.fail(f"{', '.join(missing)} not found: install the browser with "
                    "`apt-get install -y chromium chromium-driver` to run the browser test")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.fail("selenium is not installed: `pip install selenium` to run the browser test")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
                 f"--user-data-dir={profile}", "--window-size=1280,860", "--force-device-scale-factor=1"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def test_draw_save_reload_and_move_negative(tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    ws, truth, _ = build_workspace(tmp_path)
    server = start(ws)
    driver = _driver(tmp_path / "profile")
    wait = WebDriverWait(driver, 30)
    status = lambda: driver.find_element(By.ID, "status").text  # noqa: E731
    try:
        # The printed address carries the token; the page drops it from the address bar and
        # keeps it in an HttpOnly cookie that its scripts cannot read but their fetches send.
        assert "?token=" in server.url
        driver.get(server.url)
        wait.until(lambda d: d.execute_script("return document.body.dataset.ready === '1'"))
        base = server.url.split("?")[0]
        assert driver.current_url == base
        (cookie,) = driver.get_cookies()
        assert cookie["value"] == server.token and cookie["httpOnly"] and cookie["sameSite"] == "Strict"
        assert server.token not in driver.execute_script("return document.cookie + location.href")
        driver.find_element(By.ID, "new-part").send_keys("handle")
        driver.find_element(By.CSS_SELECTOR, "#add-part button").click()
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#parts li.active[data-part=handle]") and "1 part(s)" in status())

        # A vertical stroke down the middle of mug_0's handle, in image pixels.
        _, handle, body = truth["mug_0"]
        ys, xs = np.nonzero(handle)
        x_img, y0, y1 = (xs.min() + xs.max() + 1) / 2, ys.min() + 4, ys.max() - 4
        canvas = driver.find_element(By.ID, "canvas")
        rect = driver.execute_script("const r = arguments[0].getBoundingClientRect();"
                                     "return [r.width, r.height, arguments[0].width, arguments[0].height];", canvas)
        sx, sy = rect[0] / rect[2], rect[1] / rect[3]
        assert (rect[2], rect[3]) == (handle.shape[1], handle.shape[0])

        def offset(x, y):  # Selenium offsets are from the element's centre, in CSS pixels
            return round(x * sx - rect[0] / 2), round(y * sy - rect[1] / 2)

        chain = ActionChains(driver).move_to_element_with_offset(canvas, *offset(x_img, y0)).click_and_hold()
        for y in np.linspace(y0, y1, 6)[1:]:
            chain = chain.move_to_element_with_offset(canvas, *offset(x_img, y))
        chain.release().perform()
        driver.find_element(By.ID, "save").click()
        wait.until(lambda d: "saved" in status() and "unsaved" not in status())

        mask_file = tmp_path / "photos/mug/scribbles/mug/handle/mug_0.png"
        wait.until(lambda d: mask_file.is_file())
        mask = cv2.imread(str(mask_file), cv2.IMREAD_UNCHANGED) != 0
        assert mask.shape == handle.shape
        col = int(x_img)
        assert mask[int(y0) + 1: int(y1), col].all(), "the stroke's line must be scribbled"
        yy, xx = np.nonzero(mask)
        # Brush 12 px wide: nothing further than ~6 px (plus a pixel of rounding) from the line.
        assert np.abs(xx + 0.5 - x_img).max() <= 7.5 and yy.min() >= y0 - 8 and yy.max() <= y1 + 8
        assert mask.sum() > 100 and not mask[body].any()

        # Reopening shows the saved strokes (loaded from the mask PNG, not from page memory).
        driver.refresh()
        wait.until(lambda d: d.execute_script("return document.body.dataset.ready === '1'"))
        alpha = driver.execute_script(
            "const c = document.getElementById('canvas').getContext('2d');"
            "return [c.getImageData(arguments[0], arguments[1], 1, 1).data[3],"
            "        c.getImageData(2, 2, 1, 1).data[3]];", col, int((y0 + y1) / 2))
        assert alpha[0] > 0 and alpha[1] == 0
        shot = tmp_path / "annotate.png"
        driver.save_screenshot(str(shot))
        if os.environ.get("VIMEX_UPDATE_DOCS") == "1":
            DOCS.mkdir(exist_ok=True)
            shutil.copyfile(shot, DOCS / "annotate.png")

        # The check view draws a heatmap overlay of the image's size.
        driver.find_element(By.CSS_SELECTOR, ".tab[data-view=check]").click()
        driver.find_element(By.ID, "check-run").click()
        wait.until(lambda d: d.execute_script(
            "const o = document.getElementById('check-overlay'); return o.complete && o.naturalWidth === arguments[0];",
            handle.shape[1]))

        # Move one of the mined mugs to the positives: the task on disk changes at once.
        driver.find_element(By.CSS_SELECTOR, ".tab[data-view=negatives]").click()
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, ".neg"))
        card = next(c for c in driver.find_elements(By.CSS_SELECTOR, ".neg") if "a_mug_0" in c.text)
        index = int(card.get_attribute("data-index"))
        card.find_element(By.CSS_SELECTOR, "button[data-decision=positive]").click()
        wait.until(lambda d: f"#{index}: positive (saved)" in status())
        obj = TaskDescription.load(tmp_path / "photos/mug/task").objects["mug"]
        assert obj.decisions == {index: "positive"}
        assert obj.image_names[-1] == f"store:{index}" and len(obj.image_names) == 4
        assert list(obj.parts) == ["handle"]

        # Without the cookie (another browser, or after the server restarted) the bare address
        # says what to open instead.
        driver.delete_all_cookies()
        driver.get(base)
        assert "token" in driver.find_element(By.TAG_NAME, "body").text
        assert driver.execute_script("return fetch('/api/state').then(r => r.status)") == 403
    finally:
        driver.quit()
        server.shutdown()
        server.server_close()
