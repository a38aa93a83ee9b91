"""Screenshot a Rerun recording in the web viewer, headless (for reports and for checking that a recording renders).

Usage::

    python tools/rerun_screenshot.py trajectories.rrd --out trajectories.png [--wait 25] [--size 1600x1000]

Serves the recording with ``rerun X.rrd --serve-web``, opens the viewer in headless Chromium (software WebGL) with
Playwright and saves a PNG once the viewer has loaded. Needs the ``rerun`` CLI (rerun-sdk, in the project venv),
Debian's ``chromium`` and ``pip install playwright`` (its browser download is not needed: the system Chromium is
used). Exits 2 with one line when one of them is missing or the recording does not exist, 1 when the page did not
render (a blank screenshot).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic",
                 "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_port_pair() -> int:
    """A free loopback port ``p`` with ``p + 1`` free too: the web viewer's and its data server's, as
    :func:`pipeline.replay.viewer_command` assigns them."""
    for _ in range(100):
        port = _free_port()
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port + 1))
            except OSError:
                continue
        return port
    raise RuntimeError("no two adjacent free ports on 127.0.0.1")


def _wait_port(port: int, timeout: float) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.2)
    return False


def screenshot(rrd: Path, out: Path, wait_s: float = 25.0, size: tuple[int, int] = (1600, 1000),
               chromium: str = "/usr/bin/chromium") -> float:
    """Render ``rrd`` in the web viewer and write a PNG screenshot.

    Args:
        rrd: the recording.
        out: PNG path.
        wait_s: seconds to let the viewer load (its wasm bundle compiles in software) before the screenshot.
        size: viewport (width, height) in pixels.
        chromium: the Chromium executable.

    Returns:
        The standard deviation of the screenshot's pixel values (about 0 for a blank page).

    Raises:
        FileNotFoundError: the recording, ``rerun`` or Chromium is missing.
        ImportError: Playwright is not installed.
        RuntimeError: the viewer did not start serving.
    """
    from playwright.sync_api import sync_playwright

    from pipeline.replay import viewer_command

    if not rrd.is_file():
        raise FileNotFoundError(f"{rrd}: no such recording")
    web = _free_port_pair()
    grpc = web + 1  # viewer_command's data server
    cmd = viewer_command(rrd, serve=True, port=web, bind="127.0.0.1")
    if not Path(cmd[0]).exists():
        raise FileNotFoundError("rerun CLI not found (install rerun-sdk)")
    if not Path(chromium).exists():
        raise FileNotFoundError(f"{chromium} not found (apt-get install chromium)")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # the rerun script starts the native viewer as a child
    try:
        if not (_wait_port(web, 30) and _wait_port(grpc, 30)):
            raise RuntimeError("the rerun web viewer did not start serving within 30 s")
        url = (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.goto(url)
            page.wait_for_timeout(int(wait_s * 1000))
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
            browser.close()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    import numpy as np
    from PIL import Image

    return float(np.asarray(Image.open(out).convert("L"), dtype=np.float32).std())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--wait", type=float, default=25.0, help="seconds to let the viewer load")
    ap.add_argument("--size", default="1600x1000", help="viewport WIDTHxHEIGHT")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    a = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
        std = screenshot(a.rrd, a.out, a.wait, (w, h), a.chromium)
    except (FileNotFoundError, ImportError, ValueError) as e:
        print(f"rerun_screenshot: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"rerun_screenshot: {e}", file=sys.stderr)
        return 1
    if std < 2.0:
        print(f"rerun_screenshot: {a.out} is blank (pixel std {std:.2f}): the viewer did not render", file=sys.stderr)
        return 1
    print(f"{a.out} (pixel std {std:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
