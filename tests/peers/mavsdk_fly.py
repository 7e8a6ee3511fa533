"""An independent MAVLink peer for the simulated autopilots: MAVSDK-Python 4.x (its bundled C++ MAVSDK).

Run with the MAVSDK peer's own interpreter (.peers/mavsdk/bin/python, from scripts/peers.sh):

    mavsdk_fly.py --url udpin://127.0.0.1:PORT [--timeout S]

Connects, asks for telemetry rates (ArduPilot streams nothing otherwise), reads position, attitude,
flight mode and armed state, arms, takes off, flies north at 1 m/s in offboard (PX4 OFFBOARD; ArduPilot
GUIDED), stops offboard, and prints one JSON object with what it saw; each step records its error
instead of ending the run, so the test can say which step failed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

RATES = ("position", "attitude_euler", "position_velocity_ned", "in_air")


async def first(generator, timeout: float):
    """The first item of a MAVSDK subscription, or None after `timeout` s."""
    async def take():
        async for item in generator:
            return item
    try:
        return await asyncio.wait_for(take(), timeout)
    except asyncio.TimeoutError:
        return None
    finally:
        await generator.aclose()


async def until(read, predicate, timeout: float):
    """Poll the subscription `read()` until predicate(item); the last item seen and whether it held."""
    deadline = time.monotonic() + timeout
    item = None
    while time.monotonic() < deadline:
        item = await first(read(), max(0.1, deadline - time.monotonic()))
        if item is not None and predicate(item):
            return item, True
        await asyncio.sleep(0.1)
    return item, False


async def step(out: dict, name: str, coro) -> bool:
    try:
        result = await coro
        out[name] = "ok" if result is None else result
        return True
    except Exception as exc:  # a MAVSDK error is a result to report, not a crash
        out[name] = f"error: {type(exc).__name__}: {exc}"
        return False


def ned(pv) -> list[float] | None:
    return None if pv is None else [pv.position.north_m, pv.position.east_m, pv.position.down_m]


async def fly(url: str, timeout: float) -> dict:
    out: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=timeout)
        if system is None:
            out["connected"] = False
            return out
        out["connected"] = True
        out["autopilot"] = (await system.autopilot_type()).name
        telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        for name in RATES:
            await step(out.setdefault("rates", {}), name, getattr(telemetry, f"set_rate_{name}")(10.0))

        position = await first(telemetry.subscribe_position(), 5.0)
        attitude = await first(telemetry.subscribe_attitude_euler(), 5.0)
        mode = await first(telemetry.subscribe_flight_mode(), 5.0)
        armed = await first(telemetry.subscribe_armed(), 5.0)
        out["telemetry"] = {
            "position": None if position is None else [position.latitude_deg, position.longitude_deg,
                                                       position.relative_altitude_m],
            "attitude": None if attitude is None else [attitude.roll_deg, attitude.pitch_deg, attitude.yaw_deg],
            "flight_mode": None if mode is None else mode.name,
            "armed": armed,
        }

        if not await step(out, "arm", action.arm()):
            return out
        out["armed_after_arm"] = (await until(telemetry.subscribe_armed, bool, 3.0))[1]
        if not await step(out, "takeoff", action.takeoff()):
            return out
        pos, climbed = await until(telemetry.subscribe_position, lambda p: p.relative_altitude_m > 1.5, 15.0)
        out["takeoff_altitude"] = None if pos is None else pos.relative_altitude_m
        if not climbed:
            return out

        await step(out, "set_velocity", offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0)))
        await asyncio.sleep(1.2)  # PX4 wants the setpoints streaming before the switch
        if not await step(out, "offboard_start", offboard.start()):
            return out
        out["mode_in_offboard"] = (await first(telemetry.subscribe_flight_mode(), 3.0)).name
        before = await first(telemetry.subscribe_position_velocity_ned(), 3.0)
        await asyncio.sleep(3.0)
        after = await first(telemetry.subscribe_position_velocity_ned(), 3.0)
        out["ned_before"], out["ned_after"] = ned(before), ned(after)
        await step(out, "offboard_stop", offboard.stop())
        mode, _ = await until(telemetry.subscribe_flight_mode, lambda m: m.name != "OFFBOARD", 3.0)
        out["mode_after_stop"] = None if mode is None else mode.name
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", required=True, help="MAVSDK connection URL, e.g. udpin://127.0.0.1:14540")
    parser.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the autopilot")
    args = parser.parse_args()
    print(json.dumps(asyncio.run(fly(args.url, args.timeout))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
