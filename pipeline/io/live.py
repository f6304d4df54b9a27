"""Watching a run as it happens: Rerun's standard live options (``--spawn``, ``--connect``,
``--serve``, after ``rr.script_add_args``) as sinks of a :class:`rerun.RecordingStream`.

usvs commands run headless unless asked (so ``--headless`` is the default and ``--stdout`` is
left out: stdout carries the command's summary); ``--save FILE`` is Rerun's name of the file sink,
``--rrd FILE`` the same option.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import rerun as rr

__all__ = ["LiveOptions", "DEFAULT_URL", "SERVE_PORT"]

#: the viewer a bare ``--connect`` streams to (Rerun's default)
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
SERVE_PORT = 9876  # gRPC port of --serve (and of a --spawn'ed viewer)
LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class LiveOptions:
    """Where a recording streams live besides its file.

    Attributes
    ----------
    spawn : bool
        Start a native Rerun viewer and stream to it.
    connect : str or None
        Stream to a running viewer at this gRPC url (``rerun+http://HOST:PORT/proxy``).
    serve : bool
        Serve the recording on 127.0.0.1 (gRPC, port :data:`SERVE_PORT`, and the web viewer), and
        keep serving after the run until Ctrl-C.
    wait : callable, optional
        Called after a served run (default: sleep until Ctrl-C).
    """

    spawn: bool = False
    connect: str | None = None
    serve: bool = False
    wait: object = None

    @classmethod
    def from_args(cls, args) -> "LiveOptions":
        """The options of a command line's parsed arguments.

        Parameters
        ----------
        args : argparse.Namespace
            With ``spawn``, ``connect``, ``serve`` (absent ones off).

        Returns
        -------
        LiveOptions
        """
        return cls(spawn=bool(getattr(args, "spawn", False)), connect=getattr(args, "connect", None),
                   serve=bool(getattr(args, "serve", False)))

    def any(self) -> bool:
        """Whether any live sink is asked for.

        Returns
        -------
        bool
        """
        return bool(self.spawn or self.connect or self.serve)

    def sinks(self, rec: rr.RecordingStream) -> list:
        """The live sinks of a recording (a viewer is spawned here for ``spawn``).

        Parameters
        ----------
        rec : rerun.RecordingStream

        Returns
        -------
        list
            Rerun sinks (``GrpcSink``, ``GrpcServerSink``).
        """
        sinks = []
        url = self.connect
        if self.spawn:
            rec.spawn(port=SERVE_PORT, connect=False)
            url = url or DEFAULT_URL
        if url:
            sinks.append(rr.GrpcSink(url))
        if self.serve:
            sinks.append(rr.GrpcServerSink(bind_ip=LOOPBACK, port=SERVE_PORT))
        return sinks

    def started(self):
        """After the sinks are set: with ``serve``, start the web viewer and say where it is."""
        if self.serve:
            url = f"rerun+http://{LOOPBACK}:{SERVE_PORT}/proxy"
            rr.serve_web_viewer(open_browser=False, connect_to=url)
            print(f"usvs: serving the run live: `rerun {url}` (native) or the web viewer on http://{LOOPBACK}:9090",
                  file=sys.stderr)

    def finished(self):
        """After the run: with ``serve``, keep serving until Ctrl-C (``wait`` instead, if given)."""
        if not self.serve:
            return
        if self.wait is not None:
            self.wait()
            return
        print("usvs: run finished; still serving it (Ctrl-C to stop)", file=sys.stderr)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
