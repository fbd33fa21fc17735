"""Open an HTML file in Debian's headless Chromium: the rendered DOM and a screenshot."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars"]


def chromium() -> str:
    """Path of the browser; skip outside CI when it is missing (CI installs it)."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed (.ci/run installs Debian's chromium)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return exe


def render(html: Path, tmp: Path) -> tuple[str, Path]:
    """(DOM after rendering, screenshot PNG) of ``html``; fails on a browser error."""
    exe = chromium()
    profile = tmp / "chromium-profile"
    url = html.resolve().as_uri()
    dom = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", "--dump-dom", url],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    shot = tmp / "screenshot.png"
    subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={shot}",
                    "--window-size=1200,2400", url],
                   capture_output=True, text=True, timeout=120, check=True)
    return dom, shot
