"""``usvs view``: open a Rerun recording (native viewer, web viewer, or a headless screenshot)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from usvs.pipeline.cli.common import warn

__all__ = ["add_parser", "run", "image_panel_shows_content"]

DEFAULT_WINDOW_SIZE = "1600x1000"
SCREENSHOT_TRIES = 6  # the headless viewer sometimes captures before the recording has loaded
SCREENSHOT_TIMEOUT_S = 300
#: the left image panel of the default layout, as fractions of the screenshot (rows, columns)
_IMAGE_PANEL_ROWS = (0.1, 0.75)
_IMAGE_PANEL_COLS = (0.02, 0.5)
_BLANK_PANEL_STD = 10.0  # gray-level standard deviation below which the panel is blank
_ERROR_TAIL_CHARS = 200  # of the viewer's last output line, in an error


def add_parser(subparsers):
    p = subparsers.add_parser("view", help="open a Rerun recording (native viewer, web viewer, or a headless "
                                           "screenshot)",
                              description="Open a usvs recording in the Rerun viewer bundled with rerun-sdk. Without "
                                          "options: the native viewer (needs a display). --web serves the web viewer "
                                          "on 127.0.0.1. --screenshot renders the recording headless to a PNG (needs "
                                          "a Vulkan driver; Debian's mesa-vulkan-drivers gives a software one).")
    p.add_argument("recording", metavar="RUN.rrd", help="recording to open")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead")
    p.add_argument("--screenshot", default=None, metavar="OUT.png", help="render headless to this PNG and exit")
    p.add_argument("--window-size", default=DEFAULT_WINDOW_SIZE, metavar="WxH",
                   help=f"screenshot size (default: {DEFAULT_WINDOW_SIZE})")


def run(args) -> int:
    from usvs.pipeline.io.paths import check_recording

    rrd = check_recording(Path(args.recording))
    exe = _rerun_exe()
    if args.screenshot:
        from usvs.pipeline.io.paths import check_outputs

        check_outputs([rrd], files={"--screenshot": args.screenshot})
        return _screenshot(exe, rrd, Path(args.screenshot), args.window_size)
    if args.web:
        print(f"serving the web viewer for {rrd} on 127.0.0.1 (Ctrl-C to stop)", file=sys.stderr)
        return subprocess.call([exe, "--web-viewer", "--bind", "127.0.0.1", str(rrd)])
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("no display for the native viewer: use --web (browser) or --screenshot OUT.png")
    return subprocess.call([exe, str(rrd)])


def image_panel_shows_content(png: Path) -> bool:
    """True when the left image panel of a screenshot of the default layout is not blank."""
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return False
    h, w = img.shape
    panel = img[int(_IMAGE_PANEL_ROWS[0] * h): int(_IMAGE_PANEL_ROWS[1] * h),
                int(_IMAGE_PANEL_COLS[0] * w): int(_IMAGE_PANEL_COLS[1] * w)]
    return float(panel.std()) >= _BLANK_PANEL_STD


def _rerun_exe() -> str:
    """The rerun viewer beside this Python (rerun-sdk installs it), else the one on PATH."""
    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        raise ValueError("the rerun viewer executable was not found (it comes with rerun-sdk)")
    return found


def _screenshot(exe: str, rrd: Path, out: Path, window_size: str) -> int:
    """Render ``rrd`` headless to ``out``, again until the image panel shows something."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(SCREENSHOT_TRIES):
        if out.exists():
            out.unlink()
        r = subprocess.run([exe, "--headless", "--screenshot-to", str(out), "--window-size", window_size, str(rrd)],
                           capture_output=True, text=True, timeout=SCREENSHOT_TIMEOUT_S)
        if r.returncode != 0 or not out.is_file():
            tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
            raise ValueError(f"headless screenshot failed (a Vulkan driver is needed, e.g. Debian's "
                             f"mesa-vulkan-drivers): {tail[0][:_ERROR_TAIL_CHARS]}")
        if image_panel_shows_content(out):
            break
    else:
        warn(f"the image panel of {out} still looks empty after {SCREENSHOT_TRIES} tries")
    print(f"screenshot of {rrd} written to {out}")
    return 0
