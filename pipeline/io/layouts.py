"""What a usvs recording opens on: the Rerun blueprints (``rerun.blueprint``) of each kind of run,
the 3-D view framed on the probe's image plane and what it images, and the names and units of
every time series.

Points are named ``P1``, ``P2``, ... in every command (the tracker's point 0 is ``P1``; for the
instrument, P1 and P2 are Vitrani et al.'s jaw crossings M1 and M2).
"""
from __future__ import annotations

import numpy as np

__all__ = ["LAYOUTS", "SERIES_VIEWS", "blueprint", "point_name", "eye_for", "STATE_COLORS", "TARGET_COLOR",
           "TRUTH_COLOR", "DETECTION_COLOR", "state_color"]

#: the kinds of recording and their sequence timeline (what the time panel shows)
LAYOUTS = {"probe": "iteration", "instrument": "iteration", "track": "frame", "render": "frame"}

#: per layout, the time-series views: (entity origin, view name with its one unit)
SERIES_VIEWS = {
    "probe": (("plots/features", "image coordinates (px)"), ("plots/error_px", "feature error (px)"),
              ("plots/theta_u_deg", "theta-u (deg)"), ("plots/v", "probe velocity (m/s)"),
              ("plots/w", "probe angular velocity (rad/s)"), ("plots/u0_hat", "line directions ^0u (unit vector)"),
              ("plots/track_state", "track states (code)")),
    "instrument": (("plots/features_mm", "features (mm)"), ("plots/features_rad", "feature theta (rad)"),
                   ("plots/errors_mm", "feature errors (mm)"), ("plots/errors_rad", "feature errors (rad)"), ("plots/delta_mm", "jaw distance delta (mm)"),
                   ("plots/fulcrum_error_mm", "fulcrum error (mm)"), ("plots/w", "command w (rad/s)"),
                   ("plots/d_dot", "command d_dot (m/s)"), ("plots/rho", "gain blend rho (1)"),
                   ("plots/track_state", "track states (code)")),
    "track": (("plots/track", "tracked points (px)"), ("plots/truth", "true points (px)")),
    "render": (("plots/truth", "true points (px)"),),
}

#: the image view's name and unit where it is not px
IMAGE_VIEW_NAMES = {"instrument": "image (px on images, mm in F_P on ideal features)"}
#: track states drawn as colours in the image panel (the time series' code is the key's order)
STATE_COLORS = {"confirmed": (80, 160, 255), "ideal": (80, 160, 255), "fitted": (0, 220, 220),
                "tentative": (255, 255, 255), "coasting": (255, 150, 0), "merged": (200, 90, 255),
                "lost": (255, 40, 40), "missing": (128, 128, 128)}
STATE_CODES = {"confirmed": 0, "ideal": 0, "fitted": 1, "tentative": 2, "coasting": 3, "merged": 4, "lost": 5,
               "missing": 6}
TARGET_COLOR = (0, 255, 0)  # the target's cross
TRUTH_COLOR = (255, 230, 0)  # the true points
DETECTION_COLOR = (255, 255, 255)
#: the 3-D eye: this many bounding radii away from the framed points
EYE_DISTANCE = 2.6
MIN_FRAMED_RADIUS_M = 0.03
EYE_ELEVATION = 0.7  # the eye's rise per unit of horizontal distance (about 35 deg)
LEVEL_PLANE = 0.3  # a plane whose normal's horizontal part is below this is viewed along its x axis
WORLD_FRAME = "tf#/world"  # F_0: the frame of the entity ``world``


def point_name(index: int) -> str:
    """The name of a point: ``P1``, ``P2``, ...

    Parameters
    ----------
    index : int
        0-based.

    Returns
    -------
    str
    """
    return f"P{int(index) + 1}"


def state_color(state: str):
    """The colour of a track state.

    Parameters
    ----------
    state : str
        A track state (``confirmed``, ``coasting``, ...).

    Returns
    -------
    tuple of int
        RGB (0-255); an unknown state: grey.
    """
    return STATE_COLORS.get(state, STATE_COLORS["missing"])


def eye_for(points_w, plane_rotation) -> tuple[list, list]:
    """A 3-D eye framing points: looking at their centre from the side the plane's normal points to
    (or, for a level plane, from along its x axis), raised by :data:`EYE_ELEVATION` towards F_0's z.

    Parameters
    ----------
    points_w : array_like, shape (n, 3)
        The image plane's corners and what it images (m, F_0).
    plane_rotation : array_like, shape (3, 3)
        ``^0R_s``: the image plane's orientation in F_0.

    Returns
    -------
    (list, list)
        The eye's position and target (m, F_0).
    """
    pts = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), MIN_FRAMED_RADIUS_M)
    up = np.array([0.0, 0.0, 1.0])
    rot = np.asarray(plane_rotation, dtype=np.float64)
    side = rot[:, 2] - (rot[:, 2] @ up) * up
    if np.linalg.norm(side) < LEVEL_PLANE:
        side = rot[:, 0] - (rot[:, 0] @ up) * up
    direction = side / np.linalg.norm(side) + EYE_ELEVATION * up
    direction /= np.linalg.norm(direction)
    return (centre + EYE_DISTANCE * radius * direction).tolist(), centre.tolist()


def blueprint(layout: str, eye=None):
    """The blueprint of a recording: the image panel on the left; on the right the 3-D view over tabs
    of time series, one unit each; the time panel on the layout's timeline, following the newest
    data (so a finished recording opens at its last time point).

    Parameters
    ----------
    layout : str
        A key of :data:`LAYOUTS` (``probe``, ``instrument``, ``track``, ``render``).
    eye : (list, list), optional
        The 3-D view's eye position and target (m, F_0; :func:`eye_for`).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    image = rrb.Spatial2DView(origin="image", name=IMAGE_VIEW_NAMES.get(layout, "image (px)"))
    series = rrb.Tabs(*(rrb.TimeSeriesView(origin=o, name=n, plot_legend=rrb.PlotLegend(corner="LeftTop"))
                        for o, n in SERIES_VIEWS[layout]))
    right = [series]
    if layout != "track":
        controls = None
        if eye is not None:
            controls = rrb.EyeControls3D(kind="Orbital", position=eye[0], look_target=eye[1], eye_up=[0.0, 0.0, 1.0])
        # the entity frame of ``world``: a URDF's root link is also called "world" (a named frame)
        right.insert(0, rrb.Spatial3DView(origin="world", name="scene (F_0, m)", eye_controls=controls,
                                          spatial_information=rrb.SpatialInformation(target_frame=WORLD_FRAME)))
    return rrb.Blueprint(
        rrb.Horizontal(image, rrb.Vertical(*right) if len(right) > 1 else right[0], column_shares=[3, 2]),
        rrb.TimePanel(timeline=LAYOUTS[layout], play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
    )
