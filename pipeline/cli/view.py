"""``usvs view``: open a Rerun recording (native viewer, web viewer, or a headless screenshot)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from usvs.pipeline.cli.common import nonnegative_int

__all__ = ["add_parser", "run"]

DEFAULT_WINDOW_SIZE = "1600x1000"
#: seconds ``rerun rrd verify`` may take on the recording before a screenshot
VERIFY_TIMEOUT_S = 300.0


def add_parser(subparsers):
    p = subparsers.add_parser("view", help="open a Rerun recording (native viewer, web viewer, or a headless "
                                           "screenshot)",
                              description="Open a usvs recording in the Rerun viewer bundled with rerun-sdk. Without "
                                          "options: the native viewer (needs a display). --web serves the web viewer "
                                          "on 127.0.0.1. --screenshot renders the recording headless to a PNG once it "
                                          "has fully loaded, at its last time point or --time (needs a Vulkan driver; "
                                          "Debian's mesa-vulkan-drivers gives a software one). To watch a run live, "
                                          "give the command that runs it --spawn, --connect or --serve.")
    p.add_argument("recording", metavar="RUN.rrd", help="recording to open")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead")
    p.add_argument("--screenshot", default=None, metavar="OUT.png", help="render headless to this PNG and exit")
    p.add_argument("--time", type=nonnegative_int, default=None, metavar="N",
                   help="--screenshot: the iteration (servo runs) or frame (render, track) shown (default: the last)")
    p.add_argument("--each-view", action="store_true",
                   help="--screenshot: also write each view alone, as OUT_<view name>.png")
    p.add_argument("--window-size", default=DEFAULT_WINDOW_SIZE, metavar="WxH",
                   help=f"screenshot size in points (default: {DEFAULT_WINDOW_SIZE}; the PNG has 2 pixels a point "
                        "on a high-dpi display)")


def run(args) -> int:
    from usvs.pipeline.io.paths import check_recording

    rrd = check_recording(Path(args.recording))
    exe = _rerun_exe()
    if args.screenshot:
        from usvs.pipeline.io.paths import check_outputs

        check_outputs([rrd], files={"--screenshot": args.screenshot})
        return _screenshot(exe, rrd, Path(args.screenshot), args)
    if args.web:
        print(f"serving the web viewer for {rrd} on 127.0.0.1 (Ctrl-C to stop)", file=sys.stderr)
        return subprocess.call([exe, "--web-viewer", "--bind", "127.0.0.1", str(rrd)])
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("no display for the native viewer: use --web (browser) or --screenshot OUT.png")
    return subprocess.call([exe, str(rrd)])


def _rerun_exe() -> str:
    """The rerun viewer beside this Python (rerun-sdk installs it), else the one on PATH."""
    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        raise ValueError("the rerun viewer executable was not found (it comes with rerun-sdk)")
    return found


def _verify(exe: str, rrd: Path):
    """``rerun rrd verify``: a file with the right magic but corrupt messages is refused here, in a
    fraction of a second, instead of the headless viewer waiting for it to load."""
    try:
        r = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise ValueError(f"{rrd}: `rerun rrd verify` still running after {VERIFY_TIMEOUT_S:.0f} s") from None
    if r.returncode != 0:
        said = [line for line in r.stderr.splitlines() if line.startswith("Error:")] or r.stderr.splitlines()[-1:]
        raise ValueError(f"{rrd}: not a readable Rerun recording (rerun rrd verify: "
                         f"{' '.join(' '.join(said).split())[:300]})")


def _screenshot(exe: str, rrd: Path, out: Path, args) -> int:
    """Render ``rrd`` headless to ``out`` (and each view beside it with ``--each-view``)."""
    from usvs.pipeline.io.screenshot import take_screenshots

    if out.suffix.lower() != ".png":
        raise ValueError(f"--screenshot {out}: give a .png file")
    _verify(exe, rrd)
    out.parent.mkdir(parents=True, exist_ok=True)
    shots, timeline, t = take_screenshots(exe, rrd, args.window_size, args.time, args.each_view)
    written = []
    for name, png in shots.items():
        path = out if name == "viewer" else out.with_name(f"{out.stem}_{name}.png")
        path.write_bytes(png)
        written.append(path)
    at = f" at {timeline} {t}" if timeline else ""
    extra = f" (and {len(written) - 1} views beside it)" if len(written) > 1 else ""
    print(f"screenshot of {rrd}{at} written to {out}{extra}")
    return 0
