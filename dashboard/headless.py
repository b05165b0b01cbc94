"""Debian's Chromium, headless, as the benches, screenshots and browser tests run it.

Nothing is downloaded (Playwright's own browsers are never installed), and
the features that phone home are off: these machines reach only loopback.
"""

from __future__ import annotations

import os
import socket

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "WEBGL_ARGS", "free_port"]

CHROMIUM = os.environ.get("CROPNAV_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
# WebGL for viser's 3D view without a GPU (only where the 3D scene must be drawn)
WEBGL_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
