"""Rebuild the README's pictures in docs/ from the usvs commands: ``python docs/build.py``.

Runs (each a ``usvs`` command, printed as it runs):

- ``usvs render`` of the string phantom and of the instrument, one frame each -> ``docs/frames.jpg``
  (the true crossings circled);
- ``usvs demo`` and ``usvs view --screenshot`` of its recording -> ``docs/viewer.jpg``; the same for
  ``usvs servo instrument --scenario heartbeat`` -> ``docs/viewer_heartbeat.jpg`` (needs a Vulkan
  driver, e.g. Debian's mesa-vulkan-drivers; left out with a notice where there is none);
- ``usvs servo probe --scenario paper-2 --plots``, ``usvs servo instrument --scenario rotate180
  --features s2 --plots`` and ``usvs analyse p1 --plot`` -> ``docs/figures/`` (each run's
  ``index.png`` is its contact sheet);
- ``usvs bench latency --report`` -> ``docs/latency.png``; ``usvs bench real --report`` on PLUS's
  fCal recording (``tests/data/plus/``) -> ``docs/real_frame.png``, ``docs/real_errors.png``.

Takes a few minutes on 2 cores (the demo's 800 rendered and tracked iterations are most of it).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

DOCS = Path(__file__).resolve().parent
FIGURES = DOCS / "figures"
PLUS_DATA = DOCS.parent / "tests" / "data" / "plus"
JPEG_QUALITY = 85
CIRCLE_RADIUS_PX = 18


def usvs(*args: str) -> None:
    """Run one usvs command, as a user would type it."""
    print("$ usvs " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "usvs.pipeline.cli", *args], check=True)


def _first_frame(folder: Path) -> np.ndarray:
    """The first frame of a rendered sequence, the visible true crossings circled."""
    lines = (folder / "sequence.jsonl").read_text().splitlines()
    frame = json.loads(lines[1])
    image = cv2.cvtColor(cv2.imread(str(folder / frame["file"]), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2BGR)
    for t in frame["truth"]:
        if t["visible"]:
            cv2.circle(image, (int(round(t["x_px"])), int(round(t["y_px"]))), CIRCLE_RADIUS_PX, (0, 220, 255), 2)
    return image


def frames(tmp: Path) -> None:
    usvs("render", "--scene", "strings", "--frames", "1", "--out", str(tmp / "strings"))
    usvs("render", "--scene", "instrument", "--frames", "1", "--out", str(tmp / "heart"))
    left, right = _first_frame(tmp / "strings"), _first_frame(tmp / "heart")
    h = min(left.shape[0], right.shape[0])
    both = np.hstack([cv2.resize(im, (int(im.shape[1] * h / im.shape[0]), h)) for im in (left, right)])
    cv2.imwrite(str(DOCS / "frames.jpg"), both, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])


def viewer(tmp: Path) -> None:
    runs = {"viewer": ("demo", "--rrd", str(tmp / "demo.rrd")),
            "viewer_heartbeat": ("servo", "instrument", "--scenario", "heartbeat", "--steps", "300", "--rrd",
                                 str(tmp / "hb.rrd"))}
    for name, command in runs.items():
        usvs(*command)
        shot = tmp / f"{name}.png"
        try:
            usvs("view", command[-1], "--screenshot", str(shot))
        except subprocess.CalledProcessError:
            print(f"no viewer screenshot {name} (a Vulkan driver is needed)", file=sys.stderr)
            continue
        cv2.imwrite(str(DOCS / f"{name}.jpg"), cv2.imread(str(shot)), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])


def figures() -> None:
    usvs("servo", "probe", "--scenario", "paper-2", "--plots", str(FIGURES / "paper-2"))
    usvs("servo", "instrument", "--scenario", "rotate180", "--features", "s2", "--plots", str(FIGURES / "rotate180"))
    usvs("analyse", "p1", "--plot", str(FIGURES / "p1.png"))


def benchmarks(tmp: Path) -> None:
    """The latency x gain map and the tracker on PLUS's real fCal frames, from their benchmarks."""
    usvs("bench", "latency", "--report", str(tmp / "lat"))
    shutil.copyfile(tmp / "lat" / "latency.png", DOCS / "latency.png")
    usvs("bench", "real", "--recording", str(PLUS_DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"),
         "--plus-results", str(PLUS_DATA / "FreehandCalibration3NWires_fCal2.0.segmented.csv"),
         "--report", str(tmp / "real"))
    for name in ("frame", "errors"):
        shutil.copyfile(tmp / "real" / f"{name}.png", DOCS / f"real_{name}.png")


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        frames(Path(tmp))
        figures()
        benchmarks(Path(tmp))
        viewer(Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
