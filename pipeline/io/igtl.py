"""The live link over OpenIGTLink: the messages of a scanner (PLUS Server, 3D Slicer), a client
source that reconnects, and a small server.

Message formats are pyigtl's (``IMAGE``, ``TRANSFORM``, ``STRING``, ``POINT``: OpenIGTLink v1 headers,
as PLUS Server sends them); the transport is here: one reader thread per socket that timestamps each
message on reception, detects a closed or failed connection at once, and keeps the newest message per
device, several clients per server.

Devices (names as PLUS Server gives them; lengths in mm, frames as PLUS names them):

=============================== ============ ======================================================
device                          type         content
=============================== ============ ======================================================
``Image_Reference``             IMAGE        the B-mode frame (uint8, 1 x rows x cols), its matrix
                                             ``ImageToReference`` (pixel ``(i, j, 0)`` -> mm)
``ProbeToReference``            TRANSFORM    the probe holder (end effector, ``^0T_n``) in mm
``ToolToReference``             TRANSFORM    the instrument (jaws' apex frame ``F_I``) in mm
``TruthPoints`` / ``Seeds``     POINT        the feature points in Reference (mm): the simulator's
                                             truth, or seeds clicked in Slicer; the first frame's
                                             seed the tracker
``FrameInfo``                   STRING       JSON ``{"frame": k, "command": seq}``: the last command
                                             applied when the frame was acquired (usvs serve only)
``ProbeCommand``                TRANSFORM    sent by the loop: the commanded pose (mm), reached by
``ToolCommand``                              the next frame (a position-controlled robot)
``CommandTwist``                STRING       sent with it: JSON ``{"seq", "task", "pose_mm", "twist",
                                             "period_s", "image_timestamp", "held"}`` (the twist in
                                             m/s, rad/s, for a velocity-controlled robot)
``CommandAck``                  STRING       the server's reply ``{"seq": seq}`` on receipt
``TrackedPoints``               POINT        sent by the loop: its tracked points (mm, Reference),
                                             relayed by the server to the other clients (Slicer)
=============================== ============ ======================================================
"""
from __future__ import annotations

import json
import socket
import threading
import time
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import numpy as np
import pyigtl

__all__ = ["DEFAULT_PORT", "IMAGE_DEVICE", "POSE_DEVICES", "COMMAND_DEVICES", "SEED_DEVICES", "TRUTH_DEVICE",
           "TRACKED_DEVICE",
           "TWIST_DEVICE", "ACK_DEVICE", "FRAME_INFO_DEVICE", "LinkLost", "LiveFrame", "parse_igtl_url",
           "image_to_reference_mm", "matrix_mm", "matrix_m", "pixels_from_reference_mm", "reference_mm_from_pixels",
           "image_message", "transform_message", "points_message", "string_message", "read_message",
           "IgtlSource", "IgtlServer"]

DEFAULT_PORT = 18944
IMAGE_DEVICE = "Image_Reference"
POSE_DEVICES = {"probe": "ProbeToReference", "instrument": "ToolToReference"}
COMMAND_DEVICES = {"probe": "ProbeCommand", "instrument": "ToolCommand"}
#: OpenIGTLink's longest device name (bytes)
MAX_DEVICE_NAME = 20
TRUTH_DEVICE = "TruthPoints"
SEED_DEVICES = (TRUTH_DEVICE, "Seeds")
TRACKED_DEVICE = "TrackedPoints"
TWIST_DEVICE = "CommandTwist"
ACK_DEVICE = "CommandAck"
FRAME_INFO_DEVICE = "FrameInfo"
MM_PER_M = 1000.0
#: the image's slice thickness written into ImageToReference's k column (mm; Slicer shows a 2-D slice)
SLICE_MM = 1.0
#: longest wait for the rest of a message once its header came (s)
BODY_TIMEOUT_S = 5.0


class LinkLost(ConnectionError):
    """The connection to the OpenIGTLink peer is closed or failed (the reason in the message)."""


@dataclass
class LiveFrame:
    """One image received, with what came with it.

    Attributes
    ----------
    image : ndarray (rows, cols) uint8
    image_to_reference_mm : ndarray (4, 4)
        ``ImageToReference``: pixel ``(column, row, 0, 1)`` -> Reference (mm).
    timestamp_s, received_s : float
        The image's acquisition time (the sender's clock, s since 1970) and when its last byte
        arrived (this host's clock).
    poses_mm : dict
        The newest TRANSFORM of each device (4 x 4, mm) received before the image.
    points_mm : dict
        The newest POINT list of each device, (n, 3) mm in Reference.
    info : dict
        The newest ``FrameInfo`` (empty without one).
    """

    image: np.ndarray
    image_to_reference_mm: np.ndarray
    timestamp_s: float
    received_s: float
    poses_mm: dict = field(default_factory=dict)
    points_mm: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def pose_m(self, task: str):
        """The pose TRANSFORM of a task, its translation in m.

        Parameters
        ----------
        task : str
            ``probe`` (ProbeToReference: the end effector ``^0T_n``) or ``instrument``
            (ToolToReference: the jaws' apex frame F_I).

        Returns
        -------
        ndarray, shape (4, 4), or None
            The pose in Reference (m), None when none came.
        """
        M = self.poses_mm.get(POSE_DEVICES[task])
        return None if M is None else matrix_m(M)

    def points_px(self, devices=SEED_DEVICES):
        """The first of ``devices``' POINT lists that came, projected to pixels.

        Parameters
        ----------
        devices : sequence of str, optional
            POINT device names, in order of preference (default ``TruthPoints``, ``Seeds``).

        Returns
        -------
        ndarray, shape (n, 2), or None
            Column, row (px).
        """
        for name in devices:
            if name in self.points_mm:
                return pixels_from_reference_mm(self.image_to_reference_mm, self.points_mm[name])
        return None

    def truth_px(self):
        """The simulator's true points (``TruthPoints``) in pixels.

        Returns
        -------
        ndarray, shape (n, 2), or None
            Column, row (px).
        """
        return self.points_px((TRUTH_DEVICE,))

    @property
    def latency_s(self) -> float:
        """Reception minus acquisition (s): the link's image latency (same clock on both sides)."""
        return self.received_s - self.timestamp_s


def parse_igtl_url(url: str) -> tuple[str, int]:
    """The host and port of an ``igtl://HOST:PORT`` address.

    Parameters
    ----------
    url : str
        ``igtl://HOST:PORT`` (port default 18944).

    Returns
    -------
    (str, int)
        Host, port.

    Raises
    ------
    ValueError
        Another scheme, no host, or a port that is not a number in 1-65535 (naming ``--source``).
    """
    parts = urlsplit(url)
    if parts.scheme != "igtl" or not parts.hostname:
        raise ValueError(f"--source {url!r}: expected igtl://HOST:PORT (e.g. igtl://127.0.0.1:{DEFAULT_PORT})")
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError:
        raise ValueError(f"--source {url!r}: the port must be a number in 1-65535") from None
    return parts.hostname, port


def matrix_mm(M_m) -> np.ndarray:
    """A 4 x 4 rigid transform with its translation in m, in mm (as OpenIGTLink carries it).

    Parameters
    ----------
    M_m : array_like, shape (4, 4)

    Returns
    -------
    ndarray, shape (4, 4)
    """
    out = np.array(M_m, dtype=np.float64)
    out[:3, 3] *= MM_PER_M
    return out


def matrix_m(M_mm) -> np.ndarray:
    """The inverse of :func:`matrix_mm`: translation mm -> m.

    Parameters
    ----------
    M_mm : array_like, shape (4, 4)

    Returns
    -------
    ndarray, shape (4, 4)
    """
    out = np.array(M_mm, dtype=np.float64)
    out[:3, 3] /= MM_PER_M
    return out


def image_to_reference_mm(wMs, center_px, pixel_size_m) -> np.ndarray:
    """``ImageToReference`` of an image at a probe pose: pixel ``(i, j)`` ->
    ``^0T_s [(i - c_x) S_x, (j - c_y) S_y, 0]`` (Krupa & Chaumette eq. 6), in mm.

    Parameters
    ----------
    wMs : array_like, shape (4, 4)
        The probe pose ``^0T_s`` (F_s in the world = Reference, m).
    center_px : (float, float)
        Image centre ``(c_x, c_y)`` (px).
    pixel_size_m : (float, float)
        ``(S_x, S_y)`` (m/px).

    Returns
    -------
    ndarray, shape (4, 4)
        (mm; the k column of length ``SLICE_MM``).
    """
    sx, sy = (float(v) for v in pixel_size_m)
    cx, cy = (float(v) for v in center_px)
    A = np.array([[sx, 0, 0, -cx * sx], [0, sy, 0, -cy * sy], [0, 0, SLICE_MM / MM_PER_M, 0], [0, 0, 0, 1]])
    out = np.asarray(wMs, dtype=np.float64) @ A
    out[:3, :] *= MM_PER_M
    return out


def reference_mm_from_pixels(image_to_reference_mm, px) -> np.ndarray:
    """Pixels to Reference through ``ImageToReference``.

    Parameters
    ----------
    image_to_reference_mm : array_like, shape (4, 4)
        (mm).
    px : array_like, shape (n, 2)
        Column, row (px).

    Returns
    -------
    ndarray, shape (n, 3)
        Points in Reference (mm).
    """
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    h = np.column_stack([px, np.zeros(len(px)), np.ones(len(px))])
    return (h @ np.asarray(image_to_reference_mm, dtype=np.float64).T)[:, :3]


def pixels_from_reference_mm(image_to_reference_mm, p_mm) -> np.ndarray:
    """Reference points to pixels (their projection on the image plane).

    Parameters
    ----------
    image_to_reference_mm : array_like, shape (4, 4)
        (mm).
    p_mm : array_like, shape (n, 3)
        Points in Reference (mm).

    Returns
    -------
    ndarray, shape (n, 2)
        Column, row (px).
    """
    M = np.asarray(image_to_reference_mm, dtype=np.float64)
    p = np.asarray(p_mm, dtype=np.float64).reshape(-1, 3) - M[:3, 3]
    return np.linalg.lstsq(M[:3, :2], p.T, rcond=None)[0].T


def image_message(image: np.ndarray, image_to_reference: np.ndarray, timestamp: float) -> pyigtl.ImageMessage:
    """The IMAGE of a 2-D uint8 frame (sent as 1 x rows x cols: i = column, j = row).

    Parameters
    ----------
    image : ndarray, shape (rows, cols), uint8
    image_to_reference : ndarray, shape (4, 4)
        ``ImageToReference`` (mm).
    timestamp : float
        Acquisition time (s since 1970).

    Returns
    -------
    pyigtl.ImageMessage
        Device ``Image_Reference``.
    """
    return pyigtl.ImageMessage(np.ascontiguousarray(image)[np.newaxis], ijk_to_world_matrix=image_to_reference,
                               timestamp=timestamp, device_name=IMAGE_DEVICE)


def _check_name(device: str) -> None:
    """OpenIGTLink v1 device names have at most 20 bytes (longer ones arrive cut)."""
    if len(device.encode()) > MAX_DEVICE_NAME:
        raise ValueError(f"OpenIGTLink device name {device!r}: more than {MAX_DEVICE_NAME} bytes")


def transform_message(device: str, M_mm: np.ndarray, timestamp: float | None = None) -> pyigtl.TransformMessage:
    """A TRANSFORM message.

    Parameters
    ----------
    device : str
        At most 20 bytes.
    M_mm : ndarray, shape (4, 4)
        (mm).
    timestamp : float, optional
        (s since 1970).

    Returns
    -------
    pyigtl.TransformMessage

    Raises
    ------
    ValueError
        A device name longer than 20 bytes.
    """
    _check_name(device)
    return pyigtl.TransformMessage(np.asarray(M_mm), timestamp=timestamp, device_name=device)


def points_message(device: str, p_mm: np.ndarray, timestamp: float | None = None) -> pyigtl.PointMessage:
    """A POINT list; the points named ``device-1``, ``device-2``, ...

    Parameters
    ----------
    device : str
        At most 20 bytes.
    p_mm : ndarray, shape (n, 3)
        Points (mm).
    timestamp : float, optional
        (s since 1970).

    Returns
    -------
    pyigtl.PointMessage

    Raises
    ------
    ValueError
        A device name longer than 20 bytes.
    """
    _check_name(device)
    p = np.asarray(p_mm, dtype=np.float64).reshape(-1, 3)
    return pyigtl.PointMessage(positions=p, names=[f"{device}-{i + 1}" for i in range(len(p))],
                               timestamp=timestamp, device_name=device)


def string_message(device: str, content: dict, timestamp: float | None = None) -> pyigtl.StringMessage:
    """A STRING carrying one JSON object.

    Parameters
    ----------
    device : str
        At most 20 bytes.
    content : dict
        JSON-able.
    timestamp : float, optional
        (s since 1970).

    Returns
    -------
    pyigtl.StringMessage

    Raises
    ------
    ValueError
        A device name longer than 20 bytes.
    """
    _check_name(device)
    return pyigtl.StringMessage(json.dumps(content), timestamp=timestamp, device_name=device)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    """Exactly ``n`` bytes; LinkLost when the peer closes the connection."""
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise LinkLost("connection closed by the peer")
        buf += chunk
    return bytes(buf)


def read_message(sock: socket.socket):
    """The next message on a blocking socket.

    Parameters
    ----------
    sock : socket.socket

    Returns
    -------
    (pyigtl message or None, float)
        The message (None for a type pyigtl does not know) and its reception time (s since 1970).

    Raises
    ------
    LinkLost
        When the connection closes or fails.
    """
    try:
        header = _recv_exact(sock, pyigtl.MessageBase.IGTL_HEADER_SIZE)
        fields = pyigtl.MessageBase.parse_header(header)
        sock.settimeout(BODY_TIMEOUT_S)
        try:
            body = _recv_exact(sock, fields["body_size"])
        finally:
            sock.settimeout(None)
    except OSError as exc:  # reset, timeout in a body
        raise LinkLost(str(exc) or type(exc).__name__) from exc
    received = time.time()
    msg = pyigtl.MessageBase.create_message(fields["message_type"])
    if msg is not None:
        msg.unpack(fields, body)
    return msg, received


def _decode_json(msg) -> dict:
    """A STRING's JSON object, or {} when it is not one."""
    try:
        out = json.loads(msg.string)
    except (ValueError, TypeError):
        return {}
    return out if isinstance(out, dict) else {}


def _to_frame(msg, received: float, poses: dict, points: dict, info: dict) -> LiveFrame:
    """A LiveFrame from an IMAGE message (its first slice) and what came before it."""
    image = np.asarray(msg.image)
    if image.ndim == 3:
        image = image[0]
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"IMAGE {msg.device_name}: expected a 2-D single-component uint8 frame, got shape "
                         f"{image.shape} of {image.dtype}")
    return LiveFrame(np.ascontiguousarray(image), np.asarray(msg.ijk_to_world_matrix, dtype=np.float64),
                     float(msg.timestamp), received, dict(poses), dict(points), dict(info))


def _open_socket(host: str, port: int, timeout_s: float) -> socket.socket:
    """A connected TCP socket, blocking, Nagle off (small messages go at once)."""
    sock = socket.create_connection((host, port), timeout=timeout_s)
    sock.settimeout(None)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


class IgtlSource:
    """A live scanner over OpenIGTLink (``usvs serve``, PLUS Server): the newest image with the
    poses and points that came before it, the loop's commands sent back, the link's timing.

    Parameters
    ----------
    url : str
        ``igtl://HOST:PORT``.
    retries : int
        Connection attempts (the first connection and each reconnection) before giving up.
    backoff_s : float
        Wait before the first retry (s), doubled after each failed one.
    connect_timeout_s : float
        Longest wait for one connection attempt (s).

    Attributes
    ----------
    round_trips_s : list of float
        Command sent -> its ``CommandAck`` received (s), one per acknowledged command.
    command_to_image_s : list of float
        Command sent -> the first image acquired after the server applied it received (s).
    drops, reconnects : int
        Connections lost, and reconnections that succeeded.
    """

    def __init__(self, url: str, retries: int = 5, backoff_s: float = 0.1, connect_timeout_s: float = 2.0):
        self.url = url
        self.host, self.port = parse_igtl_url(url)
        self.retries, self.backoff_s, self.connect_timeout_s = int(retries), float(backoff_s), float(connect_timeout_s)
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._sock = None
        self._frame, self._arrivals, self._error = None, 0, None
        self._sent, self._awaiting = {}, {}  # seq -> send time: for the ack, for the first image showing it
        self.round_trips_s, self.command_to_image_s = [], []
        self.drops = self.reconnects = 0

    def connect(self) -> None:
        """Connect, retrying with backoff.

        Raises
        ------
        LinkLost
            Naming the address, after the last attempt.
        """
        if not self._try_connect():
            raise LinkLost(f"{self.url}: no OpenIGTLink server answers (after {self.retries} attempts)")

    def _try_connect(self) -> bool:
        """Up to ``retries`` attempts, waiting ``backoff_s * 2**i`` before retry ``i``; True once connected."""
        last = None
        for attempt in range(self.retries):
            if attempt:
                time.sleep(self.backoff_s * 2 ** (attempt - 1))
            try:
                sock = _open_socket(self.host, self.port, self.connect_timeout_s)
            except OSError as exc:
                last = exc
                continue
            with self._cond:  # a new connection: no image from it yet
                self._sock, self._error, self._frame, self._arrivals = sock, None, None, 0
            threading.Thread(target=self._read, args=(sock,), daemon=True).start()
            return True
        self.last_connect_error = str(last)
        return False

    def reconnect(self) -> bool:
        """The link was lost: close it and connect again (bounded retries).

        Returns
        -------
        bool
            True once reconnected.
        """
        self.drops += 1
        self._close_socket()
        ok = self._try_connect()
        self.reconnects += int(ok)
        return ok

    @property
    def connected(self) -> bool:
        """A connection is up and its reader has seen no error."""
        with self._cond:
            return self._sock is not None and self._error is None

    def _read(self, sock: socket.socket) -> None:
        """The reader thread of one connection: every message dispatched until the link fails."""
        poses, points, info = {}, {}, {}
        try:
            while True:
                msg, received = read_message(sock)
                if msg is not None:
                    self._dispatch(msg, received, poses, points, info)
        except (LinkLost, ValueError) as exc:
            with self._cond:
                if self._sock is sock:
                    self._error = str(exc)
                self._cond.notify_all()

    def _dispatch(self, msg, received: float, poses: dict, points: dict, info: dict) -> None:
        """File one message: a pose, points, an ack, frame info, or an image (which wakes the loop)."""
        kind, name = msg.message_type, msg.device_name
        if kind == "TRANSFORM":
            poses[name] = np.asarray(msg.matrix, dtype=np.float64)
        elif kind == "POINT":
            points[name] = np.asarray(msg.positions, dtype=np.float64).reshape(-1, 3)
        elif kind == "STRING" and name in (ACK_DEVICE, FRAME_INFO_DEVICE):
            content = _decode_json(msg)
            if name == FRAME_INFO_DEVICE:
                info.clear()
                info.update(content)
            elif (sent := self._sent.pop(content.get("seq"), None)) is not None:
                self.round_trips_s.append(received - sent)
        elif kind == "IMAGE":
            frame = _to_frame(msg, received, poses, points, info)
            self._image_shows_commands(frame)
            with self._cond:
                self._frame, self._arrivals = frame, self._arrivals + 1
                self._cond.notify_all()

    def _image_shows_commands(self, frame: LiveFrame) -> None:
        """The commands this image was acquired after (its FrameInfo): their command-to-image time."""
        applied = frame.info.get("command")
        if not isinstance(applied, int):
            return
        for seq in [s for s in self._awaiting if s <= applied]:
            self.command_to_image_s.append(frame.received_s - self._awaiting.pop(seq))

    def next_frame(self, seen: int, timeout_s: float):
        """The newest frame once more than ``seen`` images have arrived.

        Parameters
        ----------
        seen : int
            Images arrived so far (the last call's count).
        timeout_s : float
            Longest wait (s).

        Returns
        -------
        (LiveFrame or None, int)
            The frame and the count of arrivals, or ``(None, seen)`` after ``timeout_s`` without one.

        Raises
        ------
        LinkLost
            When the connection fails.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._error is None and self._arrivals <= seen:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None, seen
                self._cond.wait(left)
            if self._error is not None:
                raise LinkLost(f"{self.url}: {self._error}")
            return self._frame, self._arrivals

    def send(self, messages, seq: int | None = None) -> None:
        """Send messages at once.

        Parameters
        ----------
        messages : sequence of pyigtl messages
        seq : int, optional
            A command's number: timed to its ack and its first image.

        Raises
        ------
        LinkLost
            Not connected, or the send fails.
        """
        data = b"".join(m.pack() for m in messages)
        with self._cond:
            sock = self._sock
        if sock is None:
            raise LinkLost(f"{self.url}: not connected")
        if seq is not None:
            self._sent[seq] = self._awaiting[seq] = time.time()
        try:
            with self._send_lock:
                sock.sendall(data)
        except OSError as exc:
            raise LinkLost(f"{self.url}: {exc}") from exc

    def send_command(self, command, frame: LiveFrame) -> None:
        """Send a loop's command in answer to a frame: ``CommandTwist`` (JSON, with the pose), the pose
        as TRANSFORM (mm), the tracked points as POINT (mm, Reference).

        Parameters
        ----------
        command : usvs.pipeline.servo.live.Command
            Its pose (m) and twist (m/s, rad/s).
        frame : LiveFrame
            The frame it answers (its ImageToReference maps the tracked pixels).

        Raises
        ------
        LinkLost
            Not connected, or the send fails.
        """
        pose_mm = matrix_mm(command.pose_m)
        content = {"seq": int(command.seq), "task": command.task, "pose_mm": pose_mm.ravel().tolist(),
                   "twist": command.twist, "period_s": command.period_s,
                   "image_timestamp": command.image_timestamp_s, "held": command.held}
        messages = [string_message(TWIST_DEVICE, content), transform_message(COMMAND_DEVICES[command.task], pose_mm)]
        if command.tracked_px is not None and np.all(np.isfinite(command.tracked_px)):
            messages.append(points_message(TRACKED_DEVICE, reference_mm_from_pixels(frame.image_to_reference_mm,
                                                                                    command.tracked_px)))
        self.send(messages, seq=int(command.seq))

    def _close_socket(self) -> None:
        with self._cond:
            sock, self._sock = self._sock, None
            self._sent.clear()
            self._awaiting.clear()
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def close(self) -> None:
        """Close the connection (the reader thread ends)."""
        self._close_socket()


class IgtlServer:
    """An OpenIGTLink server for any number of clients (3D Slicer, the servo loop): what it
    broadcasts goes to all; what a client sends is kept (newest per device), a ``CommandTwist``
    acknowledged to its sender at once (``CommandAck``) and every message relayed to the others.

    Parameters
    ----------
    host : str
        The interface to listen on (``127.0.0.1``: this machine only; ``0.0.0.0``: every interface).
    port : int
        TCP port; 0 picks a free one (see :attr:`port`).
    notify : callable, optional
        Called with a message when a client connects or leaves.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, notify=None):
        self.notify = notify or (lambda message: None)
        self._listen = socket.create_server((host, port))
        self.host, self.port = self._listen.getsockname()[:2]
        self._lock = threading.Lock()
        self._clients = {}  # socket -> its send lock
        self._latest = {}  # device -> (message, reception time)
        self.received = 0
        self.connections = 0
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def url(self) -> str:
        """``igtl://HOST:PORT`` of the listening socket."""
        return f"igtl://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        """Clients connected now."""
        with self._lock:
            return len(self._clients)

    def _accept(self) -> None:
        while True:
            try:
                conn, peer = self._listen.accept()
            except OSError:  # closed
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.notify(f"client connected from {peer[0]}:{peer[1]}")
            with self._lock:
                self._clients[conn] = threading.Lock()
                self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        """One client's reader: keep, acknowledge, relay; drop the client when its link fails."""
        try:
            while True:
                msg, received = read_message(conn)
                if msg is None:
                    continue
                with self._lock:
                    self._latest[msg.device_name] = (msg, received)
                    self.received += 1
                if msg.message_type == "STRING" and msg.device_name == TWIST_DEVICE:
                    self._send_to(conn, string_message(ACK_DEVICE, {"seq": _decode_json(msg).get("seq")}).pack())
                self.broadcast([msg], skip=conn)
        except (LinkLost, ValueError) as exc:
            self.notify(f"client left ({exc})")
            self._drop(conn)

    def take(self, device: str):
        """The newest message of a device received since the last call.

        Parameters
        ----------
        device : str

        Returns
        -------
        (pyigtl message, float) or None
            The message and its reception time (s since 1970).
        """
        with self._lock:
            return self._latest.pop(device, None)

    def broadcast(self, messages, skip=None) -> None:
        """Send messages to every client (but ``skip``); a client whose link fails is dropped.

        Parameters
        ----------
        messages : sequence of pyigtl messages
        skip : socket.socket, optional
            A client not to send to (the sender of a relayed message).
        """
        data = b"".join(m.pack() for m in messages)
        with self._lock:
            targets = [c for c in self._clients if c is not skip]
        for conn in targets:
            self._send_to(conn, data)

    def _send_to(self, conn: socket.socket, data: bytes) -> None:
        with self._lock:
            lock = self._clients.get(conn)
        if lock is None:
            return
        try:
            with lock:
                conn.sendall(data)
        except OSError:
            self._drop(conn)

    def _drop(self, conn: socket.socket) -> None:
        with self._lock:
            self._clients.pop(conn, None)
        try:
            conn.close()
        except OSError:
            pass

    def close(self) -> None:
        """Stop listening and close every client's connection."""
        try:
            self._listen.shutdown(socket.SHUT_RDWR)  # wakes the accepting thread (Linux), frees the port
        except OSError:
            pass
        self._listen.close()
        with self._lock:
            clients = list(self._clients)
        for conn in clients:
            self._drop(conn)
