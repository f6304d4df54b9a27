"""``usvs serve``: a simulated scanner and robot over OpenIGTLink; and the servo loops on such a
live source (``usvs servo probe|instrument --source igtl://HOST:PORT``)."""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from usvs.pipeline.cli.common import add_output_options, positive_float, positive_int, print_result, warn

__all__ = ["add_parser", "run", "serve", "run_live_servo", "is_live_source", "live_line"]

#: the servo's wait for the server at the start and at each reconnection: attempts, first backoff (s)
CONNECT_RETRIES = 5
CONNECT_BACKOFF_S = 0.1
#: the server idles this long between checks while no client is connected (s)
IDLE_S = 0.05
MAX_RATE_HZ = 1000.0  # --rate: frames/s a scanner may be asked for (real ones give 20-200)


def add_parser(subparsers):
    p = subparsers.add_parser(
        "serve", help="stream a simulated scanner over OpenIGTLink (3D Slicer, usvs servo --source igtl://)",
        description="Render a scenario's B-mode frames and stream them over OpenIGTLink as PLUS Server does: "
                    "IMAGE Image_Reference (its ImageToReference matrix, mm), TRANSFORM ProbeToReference "
                    "(and ToolToReference), POINT TruthPoints. The simulated robot moves to the pose "
                    "commanded by a client (STRING CommandTwist or TRANSFORM ProbeCommand / ToolCommand). "
                    "Runs until Ctrl-C (or --frames).")
    p.add_argument("--task", choices=("probe", "instrument"), default="probe",
                   help="probe guidance (Krupa & Chaumette) or the instrument (Vitrani et al.) (default: probe)")
    p.add_argument("--scenario", default=None, metavar="NAME|PATH",
                   help="servo scenario (default: paper-1 for the probe, rotate180 for the instrument)")
    p.add_argument("--port", type=int, default=18944, help="TCP port (default 18944, OpenIGTLink's; 0: a free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1, this machine only; 0.0.0.0: all)")
    p.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                   help="frames per second (default: 1 / the scenario's period)")
    p.add_argument("--frames", type=positive_int, default=None,
                   help="stop after this many frames sent (frames are sent while a client is connected; "
                        "default: until Ctrl-C, which still prints the summary or --json)")
    add_output_options(p, progress=False)


def run(args) -> int:
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: must be in 0-65535, got {args.port}")
    if args.rate is not None and args.rate > MAX_RATE_HZ:
        raise ValueError(f"--rate: {args.rate:g} frames/s (allowed: up to {MAX_RATE_HZ:g})")
    try:
        stats = serve(args.task, args.scenario, args.host, args.port, args.rate, args.frames)
    except KeyboardInterrupt as exc:  # the usual way to stop a server: its figures, then the usual exit
        if getattr(exc, "stats", None) is not None:
            print_result(exc.stats, args.json, _serve_line)
        raise
    return print_result(stats, args.json, _serve_line)


def _scanner(task: str, scenario: str | None):
    """The simulated scanner and robot of a task's scenario."""
    from usvs.pipeline.servo.instrument import load_instrument_scenario
    from usvs.pipeline.servo.live import InstrumentScanner, ProbeScanner
    from usvs.pipeline.servo.probe import load_probe_scenario

    if task == "probe":
        return ProbeScanner(load_probe_scenario(scenario or "paper-1"))
    return InstrumentScanner(load_instrument_scenario(scenario or "rotate180"))


def serve(task: str, scenario: str | None, host: str, port: int, rate_hz: float | None, frames: int | None) -> dict:
    """Stream the simulated scanner until interrupted (or ``frames`` sent); returns the server's
    figures (on an interrupt they ride on the KeyboardInterrupt as ``stats``)."""
    from usvs.pipeline.cli.common import announce_kernel_compilation
    from usvs.pipeline.io.igtl import IgtlServer

    scanner = _scanner(task, scenario)
    announce_kernel_compilation(("render",))
    rate = float(rate_hz or 1.0 / scanner.sc.period_s)
    try:
        server = IgtlServer(host, port, notify=lambda message: print(f"usvs serve: {message}", file=sys.stderr,
                                                                      flush=True))
    except OSError as exc:
        raise ValueError(f"--host {host!r} --port {port}: cannot listen there "
                         f"({exc.strerror or ' '.join(str(exc).split())})") from None
    print(f"usvs serve: {scanner.sc.name} ({task}) on {server.url} at {rate:g} frames/s; Ctrl-C stops",
          file=sys.stderr, flush=True)
    stats = {"task": task, "scenario": scanner.sc.name, "url": server.url, "rate_hz": rate, "frames_sent": 0,
             "commands_applied": 0, "connections": 0}
    t0 = time.monotonic()
    try:
        _stream(server, scanner, rate, frames, stats)
    except KeyboardInterrupt as exc:
        stats["interrupted"] = True
        exc.stats = stats  # what was served until then (:func:`run` prints it)
        raise
    finally:
        server.close()
        stats["connections"] = server.connections
        stats["wall_s"] = time.monotonic() - t0
    stats["interrupted"] = False
    return stats


def _stream(server, scanner, rate: float, frames: int | None, stats: dict, stop=None) -> None:
    """The server's loop: apply the newest command, render, broadcast, keep the rate (until
    ``frames`` are sent or the event ``stop`` is set)."""
    k, applied, next_t = 0, None, time.monotonic()
    while (frames is None or k < frames) and not (stop is not None and stop.is_set()):
        if server.clients == 0:
            time.sleep(IDLE_S)
            next_t = time.monotonic()
            continue
        seq = _apply_command(server, scanner)
        if seq is not None:
            applied = seq
            stats["commands_applied"] += 1
        server.broadcast(_frame_messages(scanner, k, applied))
        k += 1
        stats["frames_sent"] = k
        next_t += 1.0 / rate
        wait = next_t - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        else:
            next_t = time.monotonic()  # behind: no burst to catch up


def _apply_command(server, scanner):
    """Move the simulated robot to the newest commanded pose: the CommandTwist's ``pose_mm`` (its
    ``seq`` returned), else a bare TRANSFORM command (seq -1); None when none came."""
    from usvs.pipeline.io.igtl import COMMAND_DEVICES, TWIST_DEVICE, matrix_m

    twist, pose = server.take(TWIST_DEVICE), server.take(COMMAND_DEVICES[scanner.task])
    if twist is not None:
        try:
            content = json.loads(twist[0].string)
            M = np.asarray(content["pose_mm"], dtype=np.float64).reshape(4, 4)
            seq = int(content["seq"])
        except (ValueError, TypeError, KeyError) as exc:
            warn(f"{TWIST_DEVICE}: not a command ({exc}); ignored")
            return None
    elif pose is not None:
        M, seq = np.asarray(pose[0].matrix, dtype=np.float64), -1
    else:
        return None
    if not np.all(np.isfinite(M)):
        warn("commanded pose with a NaN: ignored, the robot holds still")
        return None
    scanner.command(matrix_m(M))
    return seq


def _frame_messages(scanner, k: int, applied) -> list:
    """Frame ``k``'s messages, all stamped with its acquisition time: the poses, the true points,
    the frame info, the image last."""
    from usvs.pipeline.io import igtl

    t = time.time()
    f = scanner.acquire(k)
    msgs = [igtl.transform_message(igtl.POSE_DEVICES[task], igtl.matrix_mm(M), t) for task, M in f.poses_m.items()]
    M_image = igtl.image_to_reference_mm(f.wMs, f.center_px, f.pixel_size_m)
    if np.all(np.isfinite(f.truth_px)):
        msgs.append(igtl.points_message(igtl.TRUTH_DEVICE, igtl.reference_mm_from_pixels(M_image, f.truth_px), t))
    msgs.append(igtl.string_message(igtl.FRAME_INFO_DEVICE, {"frame": k, "command": applied}, t))
    msgs.append(igtl.image_message(f.image, M_image, t))
    return msgs


def _serve_line(res: dict) -> str:
    return (f"usvs serve: {res['frames_sent']} frames of {res['scenario']} ({res['task']}) sent in "
            f"{res['wall_s']:.1f} s, {res['commands_applied']} commands applied, {res['connections']} connections")


def is_live_source(source) -> bool:
    """``--source`` names a live OpenIGTLink source (``igtl://``)."""
    return isinstance(source, str) and source.startswith("igtl://")


def run_live_servo(args, task: str) -> int:
    """``usvs servo probe|instrument --source igtl://HOST:PORT``: the loop on the live images."""
    from usvs.pipeline.cli.common import announce_kernel_compilation, progress
    from usvs.pipeline.io.igtl import IgtlSource

    _refuse_simulator_options(args)
    source = IgtlSource(args.source, retries=CONNECT_RETRIES, backoff_s=CONNECT_BACKOFF_S)
    announce_kernel_compilation(("vision",))
    source.connect()
    try:
        loop, sc = _live_loop(args, task, source)
        n_steps = int(args.steps or sc.steps)
        stats = _live_stats(loop, sc, task, n_steps)
        with progress(n_steps, f"live {sc.name}", not args.no_progress, unit="it") as bar:
            _, wall = loop.run(n_steps, stats.add, progress=bar, keep=False)  # each record streamed, none kept
    finally:
        source.close()
    if not loop.steps_run.count:
        raise ConnectionError(f"{args.source}: {loop.gave_up}")
    res = _live_summary(loop, stats, wall, task)
    print_result(res, args.json, live_line)
    return 1 if loop.gave_up else 0


#: options of the simulated loops that a live run does not take: (attribute, its default)
SIMULATOR_OPTIONS = {"rrd": None, "plots": None, "spawn": False, "connect": None, "serve": False, "record": None,
                     "seed": None, "robot": "none", "faults": None}


def _refuse_simulator_options(args) -> None:
    """A live run renders nothing and drives the robot of the link: ValueError naming an option
    of the simulated loop that was given."""
    for name, default in SIMULATOR_OPTIONS.items():
        if getattr(args, name, default) != default:
            raise ValueError(f"--{name} is an option of the simulated loop, not of a live --source {args.source}")


def _live_loop(args, task: str, source):
    """The live loop of the task's scenario, its link messages on stderr."""
    from usvs.pipeline.servo.instrument import load_instrument_scenario
    from usvs.pipeline.servo.live import LiveInstrumentLoop, LiveProbeLoop
    from usvs.pipeline.servo.probe import load_probe_scenario

    def notify(message):
        warn(message)

    if task == "probe":
        sc = load_probe_scenario(args.scenario)
        return LiveProbeLoop(sc, source, notify=notify), sc
    sc = load_instrument_scenario(args.scenario)
    ga = None if args.gain_adaptation is None else args.gain_adaptation == "on"
    return LiveInstrumentLoop(sc, source, args.features, ga, args.fulcrum, notify=notify), sc


def _live_stats(loop, sc, task: str, n_steps: int):
    """The live run's running figures (:class:`usvs.pipeline.servo.live.LiveRunStats`) of its task."""
    from usvs.pipeline.servo.instrument_summary import InstrumentRunStats
    from usvs.pipeline.servo.live import LiveRunStats
    from usvs.pipeline.servo.probe_summary import ProbeRunStats

    if task == "probe":
        dirs = np.array([r.line.direction for r in sc.render_scenario().scene.reflectors])
        return LiveRunStats(loop, lambda: ProbeRunStats(sc, dirs))
    return LiveRunStats(loop, lambda: InstrumentRunStats(loop.servo.sc, "images", n_steps))


def _live_summary(loop, stats, wall: float, task: str) -> dict:
    """The task's usual summary over the steps that had an image, with the link's figures
    (``link``, over every step; ``steps`` counts them all)."""
    if task == "probe":
        res = stats.task.summary("images", "none", None, loop.sensor.pair_fits, wall)
    else:
        res = stats.task.summary(wall, None)
    res["source"], res["steps"] = loop.source.url, loop.steps_run.count
    res["link"] = loop.link_summary(wall)
    return res


def _ms(fig) -> str:
    return f"{fig['median_ms']:.1f} ms (p95 {fig['p95_ms']:.1f})" if fig else "n/a"


def live_line(res: dict) -> str:
    """The one-line summary of a live run: outcome, rate, latencies, holds, reconnections."""
    ln = res["link"]
    if "final_error_px" in res:
        outcome = f"final error {res['final_error_px']:.3f} px (true {res['final_true_error_px']:.3f} px)"
    else:
        outcome = f"final error {res['final_error']['mm']:.4f} mm / {res['final_error']['rad']:.5f} rad"
    line = (f"{res['scenario']} live on {ln['source']}: {'converged' if res['converged'] else 'NOT converged'} after "
            f"{res['steps']} iterations, {outcome}, {ln['iterations_per_s']:.1f} iterations/s; image latency "
            f"{_ms(ln['image_latency'])}, command round trip {_ms(ln['command_round_trip'])}, command to image "
            f"{_ms(ln['command_to_image'])}; held still {ln['held_steps']} times, {ln['drops']} links lost, "
            f"{ln['reconnects']} reconnected")
    if ln["hold_reasons"]:
        line += f" (last: {ln['hold_reasons'][-1]})"
    if ln["gave_up"]:
        line += f"; stopped: {ln['gave_up']}"
    return line
