"""Real headless Chromium (Debian's /usr/bin/chromium) driven by Playwright.

Nothing is downloaded: Playwright's own browsers are never installed; the
system Chromium runs with the networking features that phone home turned
off, and every request a page makes to anything but 127.0.0.1 is recorded,
so a page that tried to reach the internet fails its test.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from cropnav.dashboard.headless import CHROMIUM, CHROMIUM_ARGS, WEBGL_ARGS


def require_chromium() -> None:
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent: install Debian's chromium (.ci/setup does) to run the browser tests")


@contextmanager
def chromium(*, webgl: bool = False) -> Iterator[object]:
    """A launched Browser; closed afterwards."""
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS + (WEBGL_ARGS if webgl else []))
        try:
            yield browser
        finally:
            browser.close()


def offline_page(browser, *, viewport=(1400, 900)):
    """A page in a fresh context; ``page.outside`` lists every request it made
    to anything but 127.0.0.1 (tests assert it stays empty), and
    ``page.console_errors`` its script errors.

    Requests are observed, not intercepted: a Python route handler would hold
    every request until the test next calls into Playwright.
    """
    context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
    page = context.new_page()
    page.outside = []
    page.console_errors = []

    def on_request(request):
        if not request.url.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")):
            page.outside.append(request.url)

    page.on("request", on_request)
    page.on("websocket", lambda ws: on_request(ws) if not ws.url.startswith("ws://127.0.0.1") else None)
    # a 4xx answer is logged as "Failed to load resource"; that is the page working
    page.on(
        "console",
        lambda m: (
            page.console_errors.append(m.text)
            if m.type == "error" and "Failed to load resource" not in m.text
            else None
        ),
    )
    page.on("pageerror", lambda e: page.console_errors.append(str(e)))
    return page


def assert_clean(page) -> None:
    """The checks every browser test ends with: the page reached nothing beyond
    127.0.0.1 and had no script error."""
    assert page.outside == [], f"the page tried to reach {page.outside}"
    assert not [e for e in page.console_errors if "favicon" not in e], page.console_errors


def eventually(check, *, timeout: float = 10.0, interval: float = 0.05):
    """Run ``check`` (which asserts) until it passes or ``timeout`` s pass,
    then re-raise its last failure. What the canvas shows settles one paint
    after the state it reflects; on a loaded machine a paint can take long,
    so pixel checks poll rather than sleep a fixed time."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        try:
            return check()
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(interval)
