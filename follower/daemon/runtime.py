"""The tick: one asyncio task, run by each new frame (at most daemon.rate_hz), with a watchdog.

Each tick takes the newest frame and odometry, and carries out what the supervisor
(follower.core.supervisor) decides: it shows it the inputs (observe: the frame's verdict, the fence
margin, whether the policy runs and forgets first), runs the active policy in the one inference
thread when told to, has it decide (step) and give the command (command: through the fence, and why
it is what it is), sends that, and hands the tick's messages to the flight log's and the live view's
outlets (queues their own threads write from: a full, failed or slow disk never delays or stops the
tick). The tick takes no decision of its own. A tick whose inference is not
back within the deadline sends hover (the supervisor sees `output_late`), and while the inference
thread is still busy with a late frame the next ticks do not queue more work behind it.

When the tick runs: a camera that can say when a frame arrives (FrameSource.subscribe) rings a bell,
and the tick runs on that frame at once, so no frame waits for an unrelated clock (up to a period of
glass-to-command latency). The rate stays at most rate_hz: a frame up to RATE_SLACK of a period
earlier than the rate allows (jitter) still runs at once, one earlier still is skipped rather than
waited for (a camera faster than the rate: the next frame is newer), and over many ticks the rate
never exceeds rate_hz (a virtual schedule, as a token bucket's). When frames stop, a watchdog ticks
every FRAME_WATCHDOG_PERIODS periods on the last frame, which the supervisor then judges stale and
holds on. A camera that cannot say is ticked on absolute deadlines at rate_hz.

The tick never blocks the loop: it awaits the inference thread's result as an event, so the links'
receive callbacks, the console and the devices run meanwhile; the deadline is a timer on that wait.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from pydantic import ValidationError

from follower.config import Config, ControllerParams, describe_error
from follower.core.io import VEHICLE_ACTIONS, FrameSource, Link, LinkHealth
from follower.core.supervisor import Command, Decision, Request, Supervisor
from follower.core.types import HOVER, Control
from follower.daemon.clock import Bell, VirtualClock
from follower.daemon.collector import CollectorTimer
from follower.daemon.outlet import Outlet
from follower.core.jsonable import to_json
from follower.daemon.topics import FRAME, METADATA, encode_tick_messages
from follower.policy.base import Outputs, Policy

log = logging.getLogger("follower.daemon")

DEVICE_STOP_S = 5.0  # how long a closed camera or link may take to end its run() task
# With no new frame for this many periods the tick runs anyway (on the last frame): more than one, so
# that a frame a little late still triggers its own tick rather than losing it to the watchdog.
FRAME_WATCHDOG_PERIODS = 2.0
# A frame this fraction of a period earlier than the rate allows still ticks at once (camera and
# decoder jitter); an earlier one is skipped. Over many ticks the rate stays at most rate_hz.
RATE_SLACK = 0.25


@dataclass
class TickRecord:
    """Everything one tick knew and did; the flight log's /tick message."""

    tick: int
    time: float
    policy: str
    state: str
    output: str
    faults: tuple[str, ...]
    reason: str
    # Why the command is what it is (follower.core.supervisor.CommandSource): the policy's, limited by
    # the fence, the fence's hover, the supervisor's hold, ...; a hover and a policy's zero look alike.
    command_source: str
    frame_time: float | None
    frame_seq: int | None
    frame_age: float | None
    frame_received: float | None  # when the frame was decoded in our process (the tick's wait starts there)
    frame_arrived: float | None  # when its last packet was in, before decoding, where the decoder says
    odometry_time: float | None
    odometry_age: float | None
    odom: tuple[float, float] | None
    raw: list[float] | None  # the policy's command before the fence
    pose: list[float] | None  # the policy's estimated head pose (A1, A3)
    command: list[float] | None  # what was sent (fenced), None when nothing was sent
    inference_ms: float | None
    inference_cpu_ms: float | None  # the inference thread's CPU time for it: far below inference_ms = it waited
    link: str  # the vehicle link's connection (connecting, connected, lost)
    vehicle_mode: str | None  # the vehicle's flight mode, as the link reports it
    late_ms: float  # how late the tick started after it was due (its frame's arrival, or the watchdog)
    sent_time: float  # when the command (or nothing) went out, on the daemon's clock
    gc_ms: float = 0.0  # time the garbage collector ran since the previous tick (it holds every thread)
    gc_generation: int | None = None  # the highest generation it collected then, None: it did not run
    battery_pct: float | None = None  # the vehicle's battery, as it reports it
    vehicle_says: list[str] = field(default_factory=list)  # its messages new since the previous tick
    # The setpoint as the link encoded it for the vehicle (MAVLink: its message type and fields), None
    # when nothing went out or the link does not say: what the vehicle was actually asked to do.
    sent: dict | None = None
    frame_reason: str | None = None  # why the frame is black or corrupt (the supervisor's verdict); None: fine

    def as_dict(self) -> dict:
        return self.__dict__.copy()


@dataclass
class Stats:
    ticks: int = 0
    deadline_misses: int = 0  # ticks that started a full period late (their slot was skipped)
    late_inferences: int = 0
    per_policy_ticks: dict[str, int] = field(default_factory=dict)


def _timed_step(policy: Policy, image, odom) -> tuple[Outputs, float]:
    """The policy's step in the inference thread, with the CPU time that thread spent on it (s)."""
    t0 = time.thread_time()
    outputs = policy.step(image, odom)
    return outputs, time.thread_time() - t0


class Daemon:
    def __init__(
        self,
        config: Config,
        camera: FrameSource,
        link: Link,
        policies: dict[str, Policy],
        clock,
        *,
        flight_log=None,
        live=None,
        notifier=None,
        on_tick=None,
    ):
        if config.policies.active not in policies:
            raise ValueError(f"active policy {config.policies.active!r} not loaded ({sorted(policies)})")
        self.config = config
        self.camera = camera
        self.link = link
        self.policies = policies
        self.active = config.policies.active
        self.clock = clock
        # On a virtual clock waiting for the disk costs no flight time, so nothing is dropped there.
        block = isinstance(clock, VirtualClock)
        self.outlets = {name: Outlet(name, sink, block=block)
                        for name, sink in (("flight log", flight_log), ("live view", live)) if sink is not None}
        self.encode_errors = 0
        self.notifier = notifier
        self.on_tick = on_tick  # called with each TickRecord (the demo uses it)
        self.supervisor = Supervisor(config.supervisor, config.fence)
        self.controller: ControllerParams | None = None  # None: each policy's manifest parameters
        self.period = 1.0 / config.daemon.rate_hz
        self.deadline = config.daemon.inference_deadline_ms / 1000.0
        self.stats = Stats()
        self.last: TickRecord | None = None
        self.last_decision: Decision | None = None  # the supervisor's, as of the last tick
        self.last_frame = None  # the Frame the last tick used
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")
        self._busy: Future | None = None
        self._late_steps = 0  # steps that missed the deadline (each one ends in _report_late_step)
        self._collector = CollectorTimer()
        self._stop = asyncio.Event()
        # Flight-log times are wall-clock nanoseconds (what Foxglove shows), anchored to our clock once.
        self._wall_offset = time.time() - clock.now()
        self._next_watchdog = -math.inf
        self.link_health: LinkHealth | None = None  # as of the last tick
        self._heard_until = -math.inf  # the time of the newest vehicle message logged
        self._logged_firmware: str | None = None
        if config.controller is not None:
            self._apply_controller(config.controller)

    # ---- operator interface (the console calls these) ----

    def use(self, name: str) -> tuple[bool, str]:
        if name not in self.policies:
            return False, f"unknown policy {name!r}; loaded: {sorted(self.policies)}"
        if name != self.active:  # what it remembers is from when it last flew (not in flight now: not active)
            self._forget(self.policies[name])
        self.active = name
        return True, f"using {name}"

    def request(self, command: Request | str) -> tuple[bool, str]:
        """An operator's request (engage, hold, land, release): the supervisor's to grant; what it
        changes goes out with the next tick."""
        return tuple(self.supervisor.request(self.clock.now(), command))

    def vehicle(self, action: str) -> tuple[bool, str]:
        """An operator's action on the vehicle itself (arm, take-off, our mode, ...): never the daemon's own."""
        if action not in VEHICLE_ACTIONS:
            return False, f"unknown vehicle action {action!r}; one of {', '.join(VEHICLE_ACTIONS)}"
        ok, message = self.link.vehicle(action, self.clock.now())
        log.info("operator %s: %s", action, message)
        return bool(ok), str(message)

    def set_param(self, param: str, value) -> tuple[bool, str]:
        """Change a controller C parameter live (`controller.<name>`), validated like the config."""
        section, _, key = param.partition(".")
        if section != "controller" or key not in ControllerParams.model_fields:
            return False, f"unknown parameter {param!r}; settable: controller.{{{','.join(ControllerParams.model_fields)}}}"
        try:
            params = ControllerParams(**{**self._controller_now(), key: value})
        except ValidationError as exc:
            # The same strict, finite ranges as the config file, as one sentence naming the key
            # ("controller.distance = 20: must be a number between 0.3 and 10 m").
            errors = exc.errors()
            mine = [e for e in errors if e["loc"] and e["loc"][0] == key] or errors
            return False, describe_error(mine[0], ("controller",))
        self._apply_controller(params)
        return True, f"{param} = {getattr(params, key)}"

    def _forget(self, policy: Policy) -> None:
        """policy.reset(), in the inference thread: after a step of it still running there, never during."""
        try:
            self._executor.submit(policy.reset)
        except RuntimeError:  # the thread has stopped (the daemon too): nothing runs beside us
            policy.reset()

    def _controller_now(self) -> dict:
        """The controller C parameters in use: the operator's, else the first policy's own."""
        if self.controller is not None:
            return self.controller.model_dump()
        own = [p.controller_params() for p in self.policies.values() if p.controller_params() is not None]
        return own[0] if own else ControllerParams().model_dump()

    def _apply_controller(self, params: ControllerParams) -> None:
        self.controller = params
        for policy in self.policies.values():
            policy.configure_controller(params.model_dump())

    def status(self) -> dict:
        r, d = self.last, self.last_decision
        return {
            "time": self.clock.now(),  # the daemon's clock: the link's last_receive and messages' times are on it
            "state": self.supervisor.state.value,
            "policy": self.active,
            "inference_ms": r.inference_ms if r else None,
            "policies": sorted(self.policies),
            "ticks": self.stats.ticks,
            "deadline_misses": self.stats.deadline_misses,
            "late_inferences": self.stats.late_inferences,
            "faults": list(r.faults) if r else [],
            "reason": r.reason if r else "starting",
            "frame_reason": r.frame_reason if r else None,  # why the frame is black or corrupt
            "command_source": r.command_source if r else None,
            # A latched HOLD waits for an operator's engage; a HOLD that resumes by itself says when.
            "latched": d.latched if d else False,
            "resume_in": d.resume_in if d else None,
            "command": r.command if r else None,
            "pose": r.pose if r else None,
            "frame_age": r.frame_age if r else None,
            "odometry_age": r.odometry_age if r else None,
            "link": self.link_health.as_dict() if self.link_health else None,
            "video": self.camera.health(self.clock.now()).as_dict(),
            "flight_log": self.outlets["flight log"].status() if "flight log" in self.outlets else None,
            "live": self.outlets["live view"].status() if "live view" in self.outlets else None,
        }

    def stop(self) -> None:
        self._stop.set()

    # ---- the tick ----

    async def fly(self, duration: float, script=((0.5, "engage"),)) -> Stats:
        """Run for `duration` seconds of the daemon's clock while an operator acts on a script: (seconds
        from the start, action) pairs in time order, an action being a console command for request()
        or any callable. Actions the flight ends before are dropped. The default engages after 0.5 s."""
        start = self.clock.now()

        async def operator():
            for at, action in script:
                await self.clock.wait_until(start + at)
                self.request(action) if isinstance(action, str) else action()

        task = asyncio.ensure_future(operator())
        try:
            stats = await self.run(duration=duration)
        finally:
            if not task.done():
                task.cancel()  # it waits for a time the flight never reached (a stopped clock)
        if task.done() and not task.cancelled() and task.exception() is not None:
            raise task.exception()  # an action's own error
        return stats

    async def run(self, duration: float | None = None) -> Stats:
        """Run the camera's and the link's tasks, and tick until stop() (or for `duration` seconds of
        the daemon's clock)."""
        devices = [asyncio.ensure_future(self._device(d)) for d in (self.camera, self.link)]
        start = self.clock.now()
        end = math.inf if duration is None else start + duration - 1e-9
        subscribe = getattr(self.camera, "subscribe", None)
        bell = Bell() if callable(subscribe) else None
        if bell is not None:
            subscribe(bell.ring)
        wait = FRAME_WATCHDOG_PERIODS * self.period if bell is not None else self.period
        timer = start  # when the next tick runs without a new frame (the watchdog, or the fixed rate)
        allowed = start  # the rate limit: a frame arriving before allowed - RATE_SLACK periods is skipped
        used = None  # the sequence number of the frame the last tick ran on
        self._collector.start()
        try:
            while not self._stop.is_set():
                await self.clock.sleep_until(min(timer, end), bell)
                due = timer
                if bell is not None and bell.take():
                    frame = self.camera.latest()
                    if frame is None or frame.seq == used:
                        continue  # a ring for a frame a tick already ran on
                    arrived = min(frame.received if frame.received is not None else math.inf, self.clock.now())
                    if arrived < allowed - RATE_SLACK * self.period:
                        # Frames faster than rate_hz: skipped, not waited for (the next one is newer).
                        continue
                    due = arrived
                if due >= end:
                    break
                now = self.clock.now()
                late = now - due
                if late >= self.period:  # count the periods we missed; never burst to catch up
                    missed = int(late // self.period)
                    self.stats.deadline_misses += missed
                    due += missed * self.period
                await self.tick(now, late=max(0.0, now - due))
                used = self.last_frame.seq if self.last_frame is not None else None
                allowed = max(allowed, due) + self.period
                timer = due + wait
        finally:
            self._collector.stop()
            self.shutdown()
            await self._stop_devices(devices)
        return self.stats

    async def _stop_devices(self, devices: list[asyncio.Future]) -> None:
        """close() both, give their tasks time to finish (a decoder thread ends within its timeouts;
        one still inside a C library at interpreter exit would abort the process), then cancel."""
        for d in (self.camera, self.link):
            d.close()
        _, pending = await asyncio.wait(devices, timeout=DEVICE_STOP_S)
        for task in pending:
            task.cancel()
        await asyncio.gather(*devices, return_exceptions=True)

    @staticmethod
    async def _device(device) -> None:
        """A camera's or link's run() task. If it dies, its health goes stale and the supervisor
        holds; the tick itself goes on."""
        try:
            await device.run()
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("%s stopped", type(device).__name__)

    async def tick(self, now: float, late: float = 0.0) -> TickRecord:
        frame = self.camera.latest()
        sample = self.link.latest()
        odo = sample.odometry if sample else None
        name = self.active  # the console may switch policies while this one steps
        policy = self.policies[name]

        seen = self.supervisor.observe(now, frame, sample)
        if seen.forget:  # engaged afresh: what the policy remembers is from an earlier flight
            self._forget(policy)
        outputs, inference_ms, inference_cpu_ms, late_output = None, None, None, False
        if seen.run_policy:
            outputs, inference_ms, inference_cpu_ms, late_output = await self._infer(policy, frame.image, odo.velocity())
        finite = outputs is None or bool(np.all(np.isfinite(outputs.control)))
        # After the step: the link went on receiving meanwhile, and the decision takes what it heard.
        health = self.link_health = self.link.health(now)
        decision = self.supervisor.step(now, seen.inputs(output_finite=finite, output_late=late_output, link=health))
        order = self.supervisor.command(decision, outputs.control if outputs is not None else None, odo)
        command, sent = self._act(order, now)
        gc_ms, gc_generation = self._collector.take()

        record = TickRecord(
            tick=self.stats.ticks,
            time=now,
            policy=name,
            state=decision.state.value,
            output=decision.output.value,
            faults=decision.faults,
            reason=decision.reason,
            command_source=order.source.value,
            frame_time=frame.time if frame else None,
            frame_seq=frame.seq if frame else None,
            frame_age=(now - frame.time) if frame else None,
            frame_received=frame.received if frame else None,
            frame_arrived=frame.arrived if frame else None,
            odometry_time=sample.time if sample else None,
            odometry_age=(now - sample.time) if sample else None,
            odom=(float(odo.vx), float(odo.vy)) if odo else None,
            raw=outputs.control.tolist() if outputs is not None else None,
            pose=outputs.pose.tolist() if outputs is not None and outputs.pose is not None else None,
            command=command,
            inference_ms=inference_ms,
            inference_cpu_ms=inference_cpu_ms,
            link=health.connection.value,
            vehicle_mode=health.mode,
            late_ms=1000.0 * late,
            sent_time=self.clock.now(),
            gc_ms=gc_ms,
            gc_generation=gc_generation,
            battery_pct=health.battery.remaining_pct if health.battery else None,
            vehicle_says=self._new_vehicle_messages(health),
            sent=sent if isinstance(sent, dict) else None,
            frame_reason=decision.frame_reason,
        )
        self._account(record, decision, frame)
        return record

    def _new_vehicle_messages(self, health: LinkHealth) -> list[str]:
        new = [m for m in health.messages if m.time > self._heard_until]
        if new:
            self._heard_until = new[-1].time
        return [f"{m.severity}: {m.text}" for m in new]

    async def _infer(self, policy: Policy, image, odom) -> tuple[Outputs | None, float | None, float | None, bool]:
        """(outputs, wall ms, the inference thread's CPU ms, late)."""
        if self._busy is not None and not self._busy.done():
            self.stats.late_inferences += 1
            return None, None, None, True  # the thread is still on an earlier, late frame
        t0 = time.perf_counter()
        self._busy = self._executor.submit(_timed_step, policy, image, odom)
        done = asyncio.wrap_future(self._busy)  # set on the loop when the thread is done: no blocking wait
        await asyncio.wait((done,), timeout=self.deadline)
        if not done.done():
            self.stats.late_inferences += 1
            self._busy.add_done_callback(self._report_late_step(policy.name, t0))
            done.add_done_callback(lambda f: f.cancelled() or f.exception())  # reported there, not here
            return None, None, None, True
        try:
            outputs, cpu_s = done.result()
        except Exception as exc:  # a policy that raises is treated like one that returns NaN
            log.error("policy %s failed: %s", policy.name, exc)
            return Outputs(np.full(4, np.nan)), None, None, False
        return outputs, 1000.0 * (time.perf_counter() - t0), 1000.0 * cpu_s, False

    def _report_late_step(self, name: str, t0: float):
        """A done-callback for a step that missed its deadline: one journal line with how long it took and
        how much of that the thread computed (the first 5, then every 100th), so that an operator can
        tell a slow model or machine from a starved one."""
        self._late_steps += 1
        count = self._late_steps

        def report(future: Future) -> None:
            if count > 5 and count % 100:
                return
            wall = 1000.0 * (time.perf_counter() - t0)
            try:
                _, cpu_s = future.result()
                cpu = f"{1000.0 * cpu_s:.1f} ms of it computing"
            except Exception as exc:  # noqa: BLE001 - the step failed after its deadline
                cpu = f"then failed: {exc}"
            log.warning("late step %d of policy %s: %.1f ms (deadline %.0f ms), %s",
                        count, name, wall, 1000.0 * self.deadline, cpu)

        return report

    def _act(self, order: Command, now: float) -> tuple[list[float] | None, object]:
        """Carry out the supervisor's command: (what was sent, what the link says it sent: a dict where it says)."""
        if order.land:
            self.link.land(now)
        if order.values is None:
            return None, None
        if order.hover:
            return order.values.tolist(), self.link.hover(now)
        try:
            control = Control.from_array(order.values)  # the typed command every link takes
        except ValueError:  # the fence lets nothing non-finite through; should it ever, hover
            return HOVER.as_array().tolist(), self.link.hover(now)
        return order.values.tolist(), self.link.send(control, now)

    def _account(self, record: TickRecord, decision: Decision, frame) -> None:
        self.stats.ticks += 1
        self.last_frame = frame
        self.stats.per_policy_ticks[record.policy] = self.stats.per_policy_ticks.get(record.policy, 0) + 1
        self.last, self.last_decision = record, decision
        for tr in decision.transitions:
            log.info("%s -> %s: %s", tr.source.value, tr.target.value, tr.reason)
        self._publish(record, decision, frame)
        if self.notifier is not None and record.late_ms < 1000.0 * self.period and record.time >= self._next_watchdog:
            # Only a tick that ran on time proves the loop is healthy; ping at systemd's recommended
            # half interval (or 1 Hz without a watchdog) rather than on every tick.
            self.notifier.watchdog()
            self._next_watchdog = record.time + (self.notifier.watchdog_period or 1.0)
        if self.on_tick is not None:
            self.on_tick(record)

    def _publish(self, record: TickRecord, decision: Decision, frame) -> None:
        """Encode the tick's messages once (only those an open outlet wants) and queue them."""
        outlets = [o for o in self.outlets.values() if o.open]
        if not outlets:
            return
        t = int((record.time + self._wall_offset) * 1e9)
        try:
            wants_frames = frame is not None and any(o.wants(FRAME) for o in outlets)
            messages = encode_tick_messages(record.as_dict(), frame.image if wants_frames else None, t,
                                            transitions=decision.transitions)
            firmware = (self.link_health.detail.get("firmware") if self.link_health else None)
            if firmware and firmware != self._logged_firmware:  # known once the vehicle answered
                self._logged_firmware = firmware
                messages.append((METADATA + "vehicle_firmware", to_json({"firmware": firmware}).encode()))
        except Exception:  # noqa: BLE001 - a record that cannot be encoded is not logged; the tick goes on
            self.encode_errors += 1
            if self.encode_errors <= 5:
                log.exception("tick %d could not be encoded for the log", record.tick)
            return
        for outlet in outlets:
            outlet.put(messages, t)

    def shutdown(self) -> None:
        """Hover if we were flying, flush the log, stop the inference thread."""
        if self.supervisor.flying:
            self.link.hover(self.clock.now())
        self._executor.shutdown(wait=True, cancel_futures=True)
        # All outlets finish in parallel, within one bound: a hung disk must not stretch the stop.
        deadline = time.monotonic() + DEVICE_STOP_S
        for outlet in self.outlets.values():
            outlet.stop()
        for outlet in self.outlets.values():
            outlet.close(max(0.1, deadline - time.monotonic()))

