"""`follower sim ...`: generate the synthetic dataset, look at it, describe it.

    follower sim acquire --users 15 --minutes 3 --seed S --workers 2 --out data.h5
    follower sim preview data.h5 --out preview.png
    follower sim card data.h5 --out docs/
    follower sim vehicle --protocol ardupilot --listen udpin:127.0.0.1:14550 --truth tcp://127.0.0.1:5601
    follower sim camera --pose-from udpin:127.0.0.1:14551 --camera-port 8554
"""

from __future__ import annotations

import os
import signal
import sys
import math
from pathlib import Path

from follower.commands.args import PORT, SEED, Endpoint, InputFile, Number, OutputDir, OutputFile, add_force, count, seconds


def register(sub) -> None:
    p = sub.add_parser("sim", help="the simulated world: generate, preview and describe synthetic datasets")
    ssub = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    _add_acquire(ssub)

    v = ssub.add_parser("preview", help="contact sheet of frames with the head's projection and the labels")
    v.add_argument("file", type=InputFile())
    v.add_argument("--out", required=True, type=OutputFile(), help="output .png")
    add_force(v, "--out")
    v.add_argument("--frames", type=count(1, 1000), default=24)
    v.add_argument("--columns", type=count(1, 100), default=6)
    v.add_argument("--seed", type=SEED, default=0, help="which frames are picked")
    v.set_defaults(handler=_preview)

    c = ssub.add_parser("card", help="figures and statistics for the dataset card (docs/dataset.md)")
    c.add_argument("file", type=InputFile())
    c.add_argument("--out", default="docs", type=OutputDir(*CARD_OUTPUTS), help="folder; figures go to OUT/img/")
    add_force(c, "the card's figures in --out")
    c.set_defaults(handler=_card)

    v = ssub.add_parser("vehicle", help="a simulated vehicle speaking its real protocol on loopback (for HIL tests)")
    v.add_argument("--protocol", required=True, help=f"the vehicle: {', '.join(VEHICLES)}")
    v.add_argument("--listen", required=True,
                   help="MAVLink: udpin:127.0.0.1:PORT (answer whoever sends) or udpout:127.0.0.1:PORT (send there); "
                        "bebop: HOST:PORT of its discovery socket")
    v.add_argument("--mirror", action="append", default=[], metavar="udpout:127.0.0.1:PORT",
                   help="MAVLink: a second endpoint that gets every datagram the vehicle sends and may send to it "
                        "(SITL's --out), e.g. for follower sim camera --pose-from (repeatable)")
    v.add_argument("--seed", type=SEED, default=0, help="the simulated user and the drone's disturbances")
    v.add_argument("--user", choices=["scripted", "still"], default="scripted",
                   help="scripted: the demo's 24 s cycle of standing, sidestepping, turning, stepping; "
                        "still: standing 1.5 m in front of the drone's start, facing it")
    v.add_argument("--truth", metavar="ENDPOINT", type=Endpoint(bind=True),
                   help="ZMQ endpoint of the side channel: truth and the pilot")
    v.add_argument("--camera-port", type=PORT,
                   help="the front camera: ardupilot, px4: served on rtsp://127.0.0.1:PORT/front; "
                        "bebop: sent as H.264 RTP to UDP 127.0.0.1:PORT (the real one's 55004), described by --sdp")
    v.add_argument("--sdp", metavar="PATH", help="bebop: write the camera's SDP file here (the daemon's [video] url)")
    v.add_argument("--timecode", action="store_true",
                   help="paint each frame's render time below the picture (read it with [video] timecode = true)")
    v.add_argument("--ekf-origin-delay", type=seconds(0, 600, above=False), metavar="S",
                   help="MAVLink: seconds before the vehicle has a position (SITL: about 40)")
    v.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="MAVLink: an autopilot parameter's value at boot (repeatable)")
    v.add_argument("--clock-rate", type=Number(float, 0.5, 2.0, ""), metavar="R",
                   help="MAVLink: the vehicle clock's rate against the wall clock (PX4 SIH under load: 0.990-0.994)")
    v.add_argument("--spool-up", type=seconds(0, 30, above=False), metavar="S",
                   help="MAVLink: seconds after arming before the motors lift (ArduCopter SITL: 3.3)")
    v.add_argument("--rc", action="store_true", help="px4: an RC receiver is connected (its failsafes hand over to a pilot)")
    v.add_argument("--response", choices=["real", "ideal"],
                   help="px4: its offboard velocity loop as PX4 SIH flew it (real, the default) or stiff (ideal)")
    v.add_argument("--wall-clock", action="store_true",
                   help="the world keeps the wall clock while the process is stopped (default: it stands still, "
                        "as a simulator in lockstep does)")
    v.set_defaults(handler=_vehicle)
    v.error = _usage_error  # one line on stderr and exit 2, as the handler's own errors

    m = ssub.add_parser("camera", help="a camera for any MAVLink vehicle (ArduPilot SITL, PX4 SIH): the simulated "
                                       "room and user rendered from the pose the vehicle reports, served on RTSP")
    m.add_argument("--pose-from", required=True, metavar="ADDRESS",
                   help="the vehicle's MAVLink: udpin:127.0.0.1:PORT (where SITL's --out or sim vehicle --mirror "
                        "sends) or udpout:127.0.0.1:PORT (a port the autopilot listens on)")
    m.add_argument("--camera-port", required=True, type=PORT, help="served on rtsp://127.0.0.1:PORT/front")
    m.add_argument("--seed", type=SEED, default=0,
                   help="the simulated user, look and room: the same as follower sim vehicle --seed")
    m.add_argument("--user", choices=["scripted", "still"], default="scripted",
                   help="as follower sim vehicle's, on the vehicle's clock (time_boot_ms)")
    m.add_argument("--room", choices=["origin", "first-pose"], default="origin",
                   help="origin: the room's frame is the vehicle's local (EKF) origin, as a simulated vehicle's; "
                        "first-pose: turned and shifted so that the first pose received is where a simulated vehicle "
                        "starts, on the floor 1.5 m in front of the user, facing them (a SITL's home and heading)")
    m.add_argument("--truth", metavar="ENDPOINT", type=Endpoint(bind=True),
                   help="ZMQ endpoint of the side channel: the user's true head pose against the drone pose received")
    m.add_argument("--timecode", action="store_true",
                   help="paint each frame's render time below the picture (read it with [video] timecode = true)")
    m.set_defaults(handler=_camera)
    m.error = _usage_error


CARD_OUTPUTS = ("img/dataset_hist.png", "img/dataset_examples.png", "img/dataset_stats.json")


# follower.sim.acquire.MAX_MINUTES (not imported here: it brings the renderer; a test checks they agree)
MINUTES = Number(float, 0, 30.0, "min", above=True)


# `follower sim vehicle --protocol NAME`: the protocol class, imported only when asked for.
VEHICLES = {
    "ardupilot": "follower.sim.vehicles.ardupilot:SimArduCopter",
    "px4": "follower.sim.vehicles.px4:SimPX4",
    "bebop": "follower.sim.vehicles.bebop:SimBebop",
}



def _add_acquire(ssub) -> None:
    a = ssub.add_parser("acquire", help="record synthetic sessions into an HDF5 dataset")
    a.add_argument("--users", type=count(1, 10_000), default=15, help="sessions, one per simulated user")
    a.add_argument("--minutes", type=MINUTES, default=3.0, help="minutes per session (30 frames/s)")
    a.add_argument("--seed", type=SEED, default=0)
    a.add_argument("--workers", type=count(1, 256), default=2, help="processes, one renderer each")
    a.add_argument("--test-sessions", type=count(0, 10_000), default=3, help="whole sessions kept for test")
    a.add_argument("--standoff", nargs=2, type=Number(float, 0.0, 100.0, "m"), metavar=("MIN", "MAX"),
                   help="range the acquisition's standoff distance wanders in (default 1.0 2.0, as the standard "
                        "test set; follower.sim.acquire.STANDOFF_LIMITS bound it)")
    a.add_argument("--look-away", type=Number(float, 0.0, 30.0, "spells/min"), default=0.0, metavar="RATE",
                   help="spells per minute in which the drone turns 60-180 degrees away from the user for 1.5-4 s "
                        "(default 0, as the standard test set): frames of the room without them")
    a.add_argument("--bystanders", nargs=2, type=count(0, 3), metavar=("MIN", "MAX"),
                   help="bystanders per session, drawn uniformly (default: 0-3 at 30/30/25/15 %%)")
    a.add_argument("--crowd-behind", type=Number(float, 0.0, 1.0, "share"), default=0.0, metavar="SHARE",
                   help="share of sessions whose bystanders start behind the user, in view (default 0)")
    a.add_argument("--dark-gap", type=Number(float, 1.0, 3600.0, "s"), default=50.0, metavar="S",
                   help="mean time between very dark spells (default 50 s)")
    a.add_argument("--dark-seconds", nargs=2, type=Number(float, 0.1, 600.0, "s"), default=(1.0, 4.0),
                   metavar=("MIN", "MAX"), help="how long a dark spell lasts (default 1 4)")
    a.add_argument("--dark-level", nargs=2, type=Number(float, 0.001, 1.0, "of the light"), default=(0.04, 0.04),
                   metavar=("MIN", "MAX"), help="share of the light left in a dark spell, log-uniform (default 0.04 0.04)")
    a.add_argument("--supersample", type=count(1, 8), default=2, help="render at this multiple, then shrink")
    a.add_argument("--out", required=True, type=OutputFile(), help="output .h5 (written atomically)")
    add_force(a, "--out")
    a.add_argument("--no-progress", action="store_true")
    a.set_defaults(handler=_acquire)

def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def _usage_error(message: str):
    sys.exit(_fail(message))


def writable_output(path: str | Path) -> str | None:
    """None if `path` can be created, else a message naming it."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        return f"{path}: is a directory"
    if not parent.is_dir():
        return f"{path}: cannot write: folder {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return f"{path}: cannot write: permission denied"
    return None


def _on_sigterm(signum, frame):
    # `kill` gets the same clean-up as Ctrl-C: the .partial file is removed and nothing is left.
    raise KeyboardInterrupt


def _acquire(args) -> int:
    from follower.dataset import DatasetError
    from follower.sim.acquire import AcquireConfig, WorkerError, acquire
    from follower.sim.world import Conditions

    try:
        standoff = {"standoff": tuple(args.standoff)} if args.standoff else {}
        conditions = Conditions(bystanders=tuple(args.bystanders) if args.bystanders else None,
                                crowd_behind=args.crowd_behind, dark_gap_s=args.dark_gap,
                                dark_seconds=tuple(args.dark_seconds), dark_level=tuple(args.dark_level))
        config = AcquireConfig(users=args.users, minutes=args.minutes, seed=args.seed,
                               test_sessions=args.test_sessions, supersample=args.supersample,
                               look_away=args.look_away, conditions=conditions, **standoff)
    except ValueError as exc:
        return _fail(str(exc))
    signal.signal(signal.SIGTERM, _on_sigterm)
    import time

    t0 = time.monotonic()
    try:
        path = acquire(args.out, config, workers=args.workers, show_progress=not args.no_progress)
    except DatasetError as exc:
        return _fail(str(exc))
    except WorkerError as exc:
        print(f"error: {args.out}: not written: {exc}", file=sys.stderr)
        return 1
    elapsed = time.monotonic() - t0
    frames = config.users * config.frames
    print(f"{path}: {config.users} sessions, {frames} frames in {elapsed:.1f} s ({frames / elapsed:.1f} frames/s)")
    return 0


def _preview(args) -> int:
    from follower.dataset import DatasetError
    from follower.sim.card import contact_sheet, save_png

    try:
        sheet = contact_sheet(args.file, frames=args.frames, columns=args.columns, seed=args.seed)
        save_png(args.out, sheet)
    except DatasetError as exc:
        return _fail(str(exc))
    print(f"{args.out}: {args.frames} frames from {args.file}")
    return 0


def _card(args) -> int:
    from follower.dataset import DatasetError
    from follower.sim.card import make_card

    try:
        written = make_card(args.file, args.out)
    except DatasetError as exc:
        return _fail(str(exc))
    for p in written:
        print(p)
    return 0


def _vehicle(args) -> int:
    import importlib
    import inspect

    target = VEHICLES.get(args.protocol)
    if target is None:
        return _fail(f"--protocol {args.protocol!r}: choose one of {', '.join(VEHICLES)}")
    options: dict = {}
    if args.ekf_origin_delay is not None:
        options["ekf_origin_delay"] = args.ekf_origin_delay
    for name in ("clock_rate", "spool_up", "response"):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    if args.rc:
        options["rc"] = True
    if args.param:
        params = {}
        for item in args.param:
            name, _, value = item.partition("=")
            try:
                params[name.strip()] = float(value)
            except ValueError:
                return _fail(f"--param {item!r}: expected NAME=NUMBER")
            if not name.strip() or not math.isfinite(params[name.strip()]):
                return _fail(f"--param {item!r}: expected NAME=NUMBER with a finite number")
        options["params"] = params
    if args.mirror and args.protocol == "bebop":
        return _fail("--mirror: only with a MAVLink vehicle (--protocol ardupilot or px4)")
    for mirror in args.mirror:
        from follower.sim.vehicles.mavlink import parse_mirror

        try:
            parse_mirror(mirror)
        except ValueError as exc:
            return _fail(f"--mirror {exc}")
    if args.camera_port is not None and not 0 < args.camera_port < 65536:
        return _fail(f"--camera-port {args.camera_port}: not a port number")
    rtp = args.protocol == "bebop"  # the Bebop streams RTP to the ground station; the others serve RTSP
    if args.sdp is not None and not (rtp and args.camera_port is not None):
        return _fail("--sdp: only with --protocol bebop and --camera-port (the RTP stream it describes)")
    if rtp and args.camera_port is not None and args.sdp is None:
        return _fail("--camera-port: the bebop's RTP stream needs --sdp PATH, the SDP file the daemon reads")
    if args.sdp is not None and (problem := writable_output(args.sdp)):
        return _fail(f"--sdp {problem}")
    if args.timecode and args.camera_port is None:
        return _fail("--timecode: only with --camera-port")
    if rtp and args.camera_port is not None:
        options["stream_port"] = args.camera_port  # so it can tell a controller that asks for another
    module, _, name = target.partition(":")
    cls = getattr(importlib.import_module(module), name)
    try:
        inspect.signature(cls).bind(None, args.listen, **options)
    except TypeError:
        return _fail(f"{', '.join('--' + k.replace('_', '-') for k in options)}: not an option of {args.protocol}")
    import asyncio

    return asyncio.run(_serve_vehicle(cls, args, options))


async def _serve_vehicle(cls, args, options: dict) -> int:
    """World, protocol, side channel and camera as tasks; "ready" once all are listening; 0 on a signal."""
    from follower.sim.drone import DroneParams
    from follower.sim.vehicles.world import StillUser, VehicleWorld, serve_truth

    params = getattr(cls, "drone_params", DroneParams())  # the airframe the autopilot flies
    camera = renderer = None
    if args.camera_port is not None:
        try:
            from follower.sim.vehicles import camera as camera_module

            renderer = camera_module.renderer()
        except (ImportError, RuntimeError, OSError) as exc:
            return _fail(f"--camera-port: cannot render the camera ({exc}); it needs the sim extra (mujoco)")
    user = StillUser() if args.user == "still" else None
    world = VehicleWorld(args.seed, params=params, renderer=renderer, user=user, lockstep=not args.wall_clock)
    try:
        try:
            protocol = cls(world, args.listen, **options)
        except TypeError:  # an option of another vehicle (e.g. --rc on ardupilot)
            return _fail(f"{', '.join('--' + k.replace('_', '-') for k in options)}: not all options of {args.protocol}")
        if renderer is not None:
            camera = camera_module.CameraStream(
                world, args.camera_port, transport="rtp" if args.protocol == "bebop" else "rtsp",
                sdp=args.sdp, timecode=args.timecode)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))

    serve = protocol.run(mirrors=tuple(args.mirror)) if args.mirror else protocol.run()
    jobs = {world.run(): "world", serve: args.protocol}
    if args.truth:
        jobs[serve_truth(args.truth, world, protocol, camera)] = f"--truth {args.truth}"
    protocol_at = f"{'MAVLink' if args.protocol != 'bebop' else 'ARSDK3 discovery'} {args.listen}"
    return await _serve(world, jobs, camera, args, f"sim vehicle {args.protocol}: {protocol_at}")


async def _serve(world, jobs: dict, camera, args, banner: str) -> int:
    """Run `jobs` (coroutine -> what it is, for errors) and the camera as tasks; "ready" once all are
    listening, then `banner` with where the camera and side channel are; 0 on a signal, 1 when one ends
    on its own, 2 when they did not start."""
    import asyncio

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    tasks = {asyncio.create_task(job): name for job, name in jobs.items()}
    if camera is not None:
        tasks[asyncio.create_task(camera.run())] = f"--camera-port {args.camera_port}"
    stopped = asyncio.create_task(stop.wait())
    await asyncio.sleep(0)  # every task has run to its first wait: the side channel is bound
    if camera is not None:
        started = asyncio.create_task(camera.ready.wait())
        await asyncio.wait([*tasks, started, stopped], timeout=60.0, return_when=asyncio.FIRST_COMPLETED)
        started.cancel()
    ready = not any(t.done() for t in tasks) and (camera is None or camera.ready.is_set())
    if ready:
        print("ready", flush=True)
        from follower.progress import say

        sdp = getattr(args, "sdp", None)
        camera_at = f", camera {camera.url}" + (f" (SDP {sdp})" if sdp else "") if camera is not None else ""
        truth_at = f", side channel {args.truth}" if args.truth else ""
        say(f"{banner}{camera_at}{truth_at}")
        await asyncio.wait([*tasks, stopped], return_when=asyncio.FIRST_COMPLETED)
    ended = [t for t in tasks if t.done()]  # these stopped on their own: a failure
    world.close()
    for task in [*tasks, stopped]:
        task.cancel()
    await asyncio.gather(*tasks, stopped, return_exceptions=True)
    if stop.is_set() and not ended:
        return 0
    for task in ended:
        reason = "cancelled" if task.cancelled() else task.exception() or "stopped"
        print(f"error: {tasks[task]}: {reason}", file=sys.stderr)
    if camera is not None and not camera.ready.is_set() and not ended:
        print(f"error: --camera-port {args.camera_port}: the camera did not start", file=sys.stderr)
    return 1 if ready else 2


def _camera(args) -> int:
    import asyncio

    from follower.sim.vehicles.mavlink import parse_address

    try:
        parse_address(args.pose_from)
    except ValueError as exc:
        return _fail(f"--pose-from {exc}")
    return asyncio.run(_serve_camera(args))


async def _serve_camera(args) -> int:
    """The pose-driven camera: its MAVLink link, the world it places, the RTSP stream, the side channel."""
    from follower.sim.vehicles.pose_camera import PoseLink, PoseTelemetry, PoseWorld
    from follower.sim.vehicles.world import StillUser, serve_truth

    try:
        from follower.sim.vehicles import camera as camera_module

        renderer = camera_module.renderer()
    except (ImportError, RuntimeError, OSError) as exc:
        return _fail(f"cannot render the camera ({exc}); it needs the sim extra (mujoco)")
    world = PoseWorld(PoseTelemetry(), args.seed, user=StillUser() if args.user == "still" else None,
                      renderer=renderer, first_pose=args.room == "first-pose")
    try:
        link = PoseLink(world, args.pose_from)
        camera = camera_module.CameraStream(world, args.camera_port, timecode=args.timecode)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    jobs = {world.run(): "world", link.run(): f"--pose-from {args.pose_from}"}
    if args.truth:
        jobs[serve_truth(args.truth, world, link, camera)] = f"--truth {args.truth}"
    return await _serve(world, jobs, camera, args, f"sim camera: pose from {args.pose_from}")
