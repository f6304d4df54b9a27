"""A screenshot of a recording as a user sees it in the Rerun viewer (``usvs view --screenshot``).

A headless viewer (``rerun --headless``, a Vulkan driver needed) is started on a free loopback
port and driven through ``rerun.experimental.ViewerClient``: the recording is opened, the capture
waits until it has fully loaded, the time cursor is put on the last time point (or the one asked)
and paused, the top bar is hidden (it carries the viewer's notices: software rasterizer, Docker),
the viewer's own log notices are silenced (``RUST_LOG=error``), and the screenshot is taken once
two consecutive paints agree (the JPEG frames decode in the background).
"""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

__all__ = ["Screenshot", "take_screenshots", "free_port", "stop_process_group", "LOAD_TIMEOUT_S"]

LOAD_TIMEOUT_S = 300.0  # for the viewer to start and the recording to load
_POLL_S = 0.2
_SETTLE_S = 0.5  # between two paints compared
_MAX_PAINTS = 6
#: the sequence timelines a usvs recording is shown on, in order of preference
SEQUENCE_TIMELINES = ("iteration", "frame")


class Screenshot(dict):
    """PNG bytes by name: ``viewer`` (the whole window), and one per view (its name, slugged)."""


def free_port() -> int:
    """A TCP port free on the loopback interface now.

    Returns
    -------
    int
    """
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def _connect(url: str, proc, deadline: float):
    """A ViewerClient of the viewer at ``url`` once it answers."""
    from rerun.experimental import ViewerClient

    while True:
        try:
            client = ViewerClient.connect(url)
            client.get_state()
            return client
        except (ConnectionError, RuntimeError, OSError):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise ValueError("the headless Rerun viewer did not start (a Vulkan driver is needed, e.g. "
                                 "Debian's mesa-vulkan-drivers)") from None
            time.sleep(_POLL_S)


def _loaded(client, rrd: Path, deadline: float):
    """Open ``rrd`` and wait until it has fully loaded; returns the viewer's state."""
    client.open(str(rrd.resolve()))
    while True:
        state = client.get_state()
        rec = state.recordings[0] if state.recordings else None
        if not state.loading and rec is not None and rec.timelines and all(t.end is not None for t in rec.timelines):
            return state
        if time.monotonic() > deadline:
            raise ValueError(f"recording {rrd}: still loading after {LOAD_TIMEOUT_S:.0f} s")
        time.sleep(_POLL_S)


def _seek(client, state, rrd: Path, at: int | None) -> tuple[str | None, int | None]:
    """Pause the cursor at ``at`` (default: the last time point) of the recording's sequence timeline."""
    rec = state.recordings[0]
    timelines = {t.name: t for t in rec.timelines}
    name = next((n for n in SEQUENCE_TIMELINES if n in timelines), None)
    if name is None:
        return None, None
    tl = timelines[name]
    t = tl.end if at is None else int(at)
    if not tl.start <= t <= tl.end:
        raise ValueError(f"--time {t}: outside the recording's {name} range {tl.start}..{tl.end} ({rrd})")
    client.set_time(name, sequence=t, play_state="paused")
    return name, t


def _hide_top_bar(client):
    bp = client.get_blueprint()
    layout = dict(bp.blueprint)
    layout["/top_panel"] = {"PanelBlueprint": {"state": "Hidden"}}
    client.set_blueprint(layout, store_id=bp.store_id)


def _settled(capture) -> bytes:
    """``capture()`` again until two consecutive pictures are the same (at most a few times)."""
    last = capture()
    for _ in range(_MAX_PAINTS):
        time.sleep(_SETTLE_S)
        now = capture()
        if now == last:
            break
        last = now
    return last


def take_screenshots(exe: str, rrd: str | Path, window_size: str, at: int | None = None,
                     each_view: bool = False) -> tuple[Screenshot, str | None, int | None]:
    """Screenshots of a recording in a headless Rerun viewer, once loaded.

    Parameters
    ----------
    exe : str
        The viewer's executable (``rerun``).
    rrd : str or pathlib.Path
        The recording.
    window_size : str
        ``WxH`` (points).
    at : int, optional
        The time point to show on the sequence timeline; default the last.
    each_view : bool, optional
        Also one PNG per view.

    Returns
    -------
    shots : Screenshot
        PNG bytes: ``viewer`` (the whole window) and, with ``each_view``, every view by its name.
    timeline : str or None
        The timeline shown (``iteration`` or ``frame``).
    t : int or None
        The time point shown.

    Raises
    ------
    ValueError
        The viewer does not start (no Vulkan driver), the recording does not load within
        ``LOAD_TIMEOUT_S``, or ``at`` is outside the timeline.
    """
    rrd = Path(rrd)
    port = free_port()
    env = dict(os.environ, RUST_LOG="error")
    proc = subprocess.Popen([exe, "--headless", "--window-size", window_size, "--port", str(port), "--bind",
                             "127.0.0.1", "--hide-welcome-screen"], env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + LOAD_TIMEOUT_S
        client = _connect(f"rerun+http://127.0.0.1:{port}/proxy", proc, deadline)
        state = _loaded(client, rrd, deadline)
        timeline, t = _seek(client, state, rrd, at)
        _hide_top_bar(client)
        shots = Screenshot(viewer=_settled(client.take_screenshot))
        if each_view:
            for view in client.get_state().views:
                try:
                    shots[_slug(view.name)] = client.take_screenshot(view.view_id)
                except (RuntimeError, ValueError, ConnectionError):
                    continue  # a view in a tab not shown is not painted
        return shots, timeline, t
    finally:
        stop_process_group(proc)


def stop_process_group(proc, timeout_s: float = 10.0):
    """End a process and what it started (the ``rerun`` script runs the viewer as a child), started
    with ``start_new_session=True``: SIGTERM to its group, SIGKILL after ``timeout_s``.

    Parameters
    ----------
    proc : subprocess.Popen
    timeout_s : float, optional
        (s).
    """
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout_s)
    except ProcessLookupError:
        pass
