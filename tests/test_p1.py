"""Property P1 (Vitrani et al. 2007, section III-B): its margin per cell and the cells not imaged."""
import json

import numpy as np

from usvs.control.instrument import FEATURE_SETS, InstrumentPose, crossings, p1_grid, p1_property, rotation_zxy
from usvs.pipeline.cli import main

T_HEIGHT = 0.04
PHI = np.radians(15.0)
DEPTHS = (0.02, 0.03)
THETAS = (0.0, 1.0)


def test_p1_margin_is_the_smallest_eigenvalue_and_positive_where_p1_holds():
    alphas, betas = np.arange(120, 241, 30), np.arange(-40, 41, 20)
    res = p1_grid(alphas, betas, DEPTHS, T_HEIGHT, PHI, thetas=THETAS)
    T = np.array([0.0, 0.0, T_HEIGHT])
    for fs in FEATURE_SETS:
        r = res[fs]
        assert r["holds"] == r["configurations"] == len(alphas) * len(betas) * len(DEPTHS) * len(THETAS)
        for ia, a in enumerate(alphas):
            for ib, b in enumerate(betas):
                eig = [p1_property(InstrumentPose(T, rotation_zxy(th, np.radians(a), np.radians(b)), d, PHI), fs)
                       ["eigenvalues"].real.min() for d in DEPTHS for th in THETAS]
                assert np.isclose(r["margin_map"][ia][ib], min(eig), rtol=1e-12)
                assert r["map"][ia][ib] == 1.0 and r["margin_map"][ia][ib] > 0 and r["imaged_map"][ia][ib] == 1.0
        m = np.array(r["margin_map"], dtype=float)
        # the estimate is exact at (alpha, beta) = (pi, 0) (eqs. 7-8): margin 1 there, less away from it
        assert np.isclose(m[2, 2], 1.0, atol=1e-9) and m.min() < 0.9 and np.isclose(r["margin_min"], m.min())


def test_p1_cells_outside_the_image_are_reported_not_imaged():
    alphas, betas = np.array([120.0, 180.0]), np.array([0.0])
    extent = (-0.01, 0.01, -0.01, 0.01)  # a 20 x 20 mm image
    res = p1_grid(alphas, betas, DEPTHS, T_HEIGHT, PHI, thetas=THETAS, image_extent_m=extent)
    pose = InstrumentPose(np.array([0.0, 0.0, T_HEIGHT]), rotation_zxy(0.0, np.radians(120), 0.0), 0.02, PHI)
    assert np.abs(crossings(pose)[0][:, 0]).max() > 0.01  # alpha 120 deg: the jaws cross outside it
    assert res["image_extent_mm"] == [-10.0, 10.0, -10.0, 10.0]
    for fs in FEATURE_SETS:
        r = res[fs]
        assert r["map"][0][0] is None and r["margin_map"][0][0] is None and r["imaged_map"][0][0] == 0.0
        assert r["imaged_map"][1][0] == 1.0 and r["margin_map"][1][0] > 0
        assert r["not_imaged"] == len(DEPTHS) * len(THETAS) and r["configurations"] == len(DEPTHS) * len(THETAS)
    whole = p1_grid(alphas, betas, DEPTHS, T_HEIGHT, PHI, thetas=THETAS)
    assert whole["s2"]["imaged_map"][0][0] == 1.0 and whole["image_extent_mm"] is None


def test_cli_analyse_p1_json_keys_image_and_plot(tmp_path, capsys):
    args = ["analyse", "p1", "--alpha-deg", "150:180:30", "--beta-deg=0:0:1", "--depth-mm", "20,30", "--json"]
    assert main(args + ["--image-mm", "20,20", "--plot", str(tmp_path / "p1.png")]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("configurations", "holds", "real", "not_imaged", "fails", "map", "margin_map", "imaged_map",
                "margin_min"):
        assert key in res["s1"] and key in res["s2"]
    assert res["s2"]["map"] == [[None], [1.0]] and res["s2"]["imaged_map"] == [[0.0], [1.0]]
    assert (tmp_path / "p1.png").stat().st_size > 5000
    assert main(args) == 0  # default: the instrument render scene's 108 x 86.4 mm image, alpha 150 in it
    default = json.loads(capsys.readouterr().out)
    assert default["image_extent_mm"] == [-54.0, 54.0, -43.2, 43.2] and default["s2"]["imaged_map"][0][0] > 0
    assert main(args + ["--image-mm", "none"]) == 0 and json.loads(capsys.readouterr().out)["image_extent_mm"] is None
    assert main(args + ["--image-mm", "20"]) == 2
    assert "usvs: error: --image-mm" in capsys.readouterr().err


def test_p1_map_shows_the_margin_and_white_where_not_imaged(tmp_path):
    import matplotlib.pyplot as plt

    from usvs.pipeline.io.plots import write_p1_map

    alphas, betas = np.arange(120, 241, 30), np.arange(-40, 41, 20)
    pictures = {}
    for name, extent in (("plane", None), ("small", (-0.01, 0.01, -0.01, 0.01))):
        res = p1_grid(alphas, betas, DEPTHS, T_HEIGHT, PHI, thetas=THETAS, image_extent_m=extent)
        rgb = plt.imread(str(write_p1_map(tmp_path / f"{name}.png", res)))[..., :3]
        pictures[name] = rgb, res
    rgb, res = pictures["plane"]
    panel = rgb[:, : rgb.shape[1] * 2 // 5]  # the s1 panel, not the colour bar
    saturated = panel[(panel.max(axis=2) - panel.min(axis=2)) > 0.3]  # the map's cells, not text or lines
    cells = {tuple(c) for c in np.round(saturated * 20).astype(int)}
    assert len(cells) > 6  # not one uniform colour (a uniform map gives 3 here): the margin varies
    white = {name: int(np.all(pic >= 0.999, axis=2).sum()) for name, (pic, _) in pictures.items()}
    not_imaged = sum(v is None for row in pictures["small"][1]["s1"]["margin_map"] for v in row)
    # each not-imaged cell (~9000 px at this size) turns white, in both panels
    assert not_imaged > 0 and white["small"] - white["plane"] > 2 * 5000 * not_imaged
