"""Track bright points in a user's own folder of B-mode frames and plot their tracks (PNG).

    python examples/track_folder.py FOLDER X,Y [X,Y ...] [--plot tracks.png]

FOLDER: the frames (PNG/JPEG/TIFF, any scanner's, sorted by name); X,Y: each point in the first frame (px).
"""
import argparse
from pathlib import Path

import cv2
import matplotlib
import numpy as np

import usvs

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("folder", type=Path)
parser.add_argument("seeds", nargs="+", help="X,Y of each point in the first frame (px)")
parser.add_argument("--plot", type=Path, default=Path("tracks.png"))
args = parser.parse_args()
files = sorted(f for f in args.folder.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff"))
frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
seeds = np.array([[float(v) for v in s.split(",")] for s in args.seeds])
tracker = usvs.Tracker(usvs.TrackerConfig(n_points=len(seeds)), seeds=seeds)
grain, config = usvs.estimate_grain_px(frames[0]), usvs.DetectorConfig()
tracks = np.array([[(e.x, e.y) for e in tracker.update(usvs.detect_blobs(f, config, grain, tracker.search_regions()))]
                   for f in frames])  # (frames, points, 2) px
plt.imshow(frames[-1], cmap="gray")
for i in range(len(seeds)):
    plt.plot(tracks[:, i, 0], tracks[:, i, 1], "-", lw=1.5, label=f"point {i + 1}")
plt.legend(), plt.title(f"{len(frames)} frames of {args.folder.name}"), plt.savefig(args.plot, dpi=100)
for i in range(len(seeds)):
    print(f"point {i + 1}: from ({tracks[0, i, 0]:.1f}, {tracks[0, i, 1]:.1f}) to ({tracks[-1, i, 0]:.1f}, "
          f"{tracks[-1, i, 1]:.1f}) px over {len(frames)} frames")
print(f"plot: {args.plot}")
