"""Headless Chromium for the cohort page: :func:`find_chromium` finds the binary (``chromium``,
``chromium-browser`` or ``google-chrome``, or ``CALYXCHECK_CHROMIUM``) and
:func:`screenshot_html` renders a page to a PNG, with a timeout and the browser's process
group killed on the way out.
"""

from __future__ import annotations

# cv2 first: importing it after pycolmap crashed cv2.imwrite of a PNG (see meshrender.py).
import cv2  # isort: skip

import logging
import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

from ..io import atomic_path

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- screenshots
_CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str:
    """The headless browser to use: ``$CALYXCHECK_CHROMIUM``, else the first of
    ``chromium``, ``chromium-browser``, ``google-chrome`` on the ``PATH``.

    Raises
    ------
    RuntimeError
        None is found (the message says what to install).
    """
    env = os.environ.get("CALYXCHECK_CHROMIUM")
    if env:
        found = shutil.which(env)
        if found is None:
            raise RuntimeError(f"CALYXCHECK_CHROMIUM={env!r} is not an executable")
        return found
    for name in _CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    raise RuntimeError(
        "no headless Chromium found (looked for $CALYXCHECK_CHROMIUM, then "
        f"{', '.join(_CHROMIUM_NAMES)} on the PATH): install the Debian package 'chromium' "
        "(apt-get install chromium; `make test` does this) or point CALYXCHECK_CHROMIUM at a "
        "Chromium/Chrome binary")


def screenshot_html(html_path: str | os.PathLike, out_png: str | os.PathLike, *,
                    width: int = 1280, height: int = 2000, timeout_s: float = 60) -> Path:
    """Render an HTML file with headless Chromium and save the window as a PNG.

    Parameters
    ----------
    html_path : path-like
        The page (e.g. from :func:`cohort_html`).
    out_png : path-like
        Destination, written atomically; ``width`` x ``height`` px (the top of the page).
    width, height : int
        Browser window size, px.
    timeout_s : float
        Chromium is killed (with its child processes) after this many seconds.

    Returns
    -------
    pathlib.Path
        ``out_png``.

    Raises
    ------
    FileNotFoundError
        ``html_path`` does not exist.
    RuntimeError
        No Chromium (see :func:`find_chromium`), it failed, timed out, or wrote no image.
    """
    html_path = Path(html_path).resolve()
    if not html_path.is_file():
        raise FileNotFoundError(f"{html_path}: HTML page not found")
    binary = find_chromium()
    out_png = Path(out_png)
    with tempfile.TemporaryDirectory(prefix="calyxcheck-chromium-") as profile, \
            atomic_path(out_png) as tmp:
        cmd = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
               "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
               "--hide-scrollbars", f"--window-size={int(width)},{int(height)}",
               f"--screenshot={Path(tmp).resolve()}", html_path.as_uri()]
        env = {**os.environ, "HOME": profile, "XDG_CONFIG_HOME": profile,
               "XDG_CACHE_HOME": profile}
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        try:
            output, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.communicate()
            raise RuntimeError(f"{binary} did not render {html_path} within {timeout_s:g} s")
        tail = output.decode("utf-8", "replace")[-2000:]
        if proc.returncode != 0:
            raise RuntimeError(f"{binary} failed (exit {proc.returncode}) rendering "
                               f"{html_path}:\n{tail}")
        if not Path(tmp).is_file() or Path(tmp).stat().st_size == 0:
            raise RuntimeError(f"{binary} wrote no screenshot of {html_path}:\n{tail}")
        img = cv2.imread(str(tmp), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RuntimeError(f"{binary} wrote an unreadable screenshot of {html_path}")
    logger.info("wrote %s: screenshot %dx%d of %s", out_png, img.shape[1], img.shape[0],
                html_path)
    return out_png
