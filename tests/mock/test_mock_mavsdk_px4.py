"""The real MAVSDK (v4, native library) discovers and flies a PX4-personality mock vehicle.

A passive pymavlink listener on the GCS port records the same stream with simulated
timestamps (time_boot_ms), so the displacement check is v * t in simulated time.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest
from mock_helpers import free_base_port

from bridge.mavlink.autopilots import AUTOPILOTS
from bridge.mavlink.codec import MavlinkCodec

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

SPEED = 2.0
TAKEOFF_ALT_M = 3.0
V_N, V_E = 2.0, 1.0


class Recorder(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.codec = MavlinkCodec(250, 190)
        self.msgs: list[Any] = []

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.msgs.extend(self.codec.parse_buffer(data))


async def until(pred: Any, timeout_s: float, what: str, period_s: float = 0.05) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = await pred()
        if value:
            return value
        await asyncio.sleep(period_s)
    raise AssertionError(f"timed out waiting for {what}")


async def within(coro: Any, timeout_s: float) -> Any:
    async with asyncio.timeout(timeout_s):
        return await coro


async def fly(base: int, gcs_port: int) -> Recorder:
    loop = asyncio.get_running_loop()
    transport, rec = await loop.create_datagram_endpoint(
        Recorder, local_addr=("127.0.0.1", gcs_port)
    )
    cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    sdk = mavsdk.Mavsdk(cfg)
    try:
        await sdk.add_any_connection(f"udpin://0.0.0.0:{base}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK did not discover the mock"
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        async def healthy() -> bool:
            h = await tel.health()
            return bool(
                h.is_global_position_ok
                and h.is_local_position_ok
                and h.is_home_position_ok
                and h.is_armable
                and await tel.health_all_ok()
            )

        await until(healthy, 15.0, "health all OK")
        pos = await tel.position()
        assert abs(pos.latitude_deg - 47.397742) < 1e-5

        assert await action.get_takeoff_altitude() == pytest.approx(2.5)  # MIS_TAKEOFF_ALT
        await action.set_takeoff_altitude(TAKEOFF_ALT_M)
        assert await action.get_takeoff_altitude() == pytest.approx(TAKEOFF_ALT_M)
        await action.arm()
        await until(tel.armed, 5.0, "armed")
        await action.takeoff()

        async def hold_mode() -> bool:
            return bool((await tel.flight_mode()).name == "HOLD")

        async def at_altitude() -> bool:
            p = await tel.position()
            return bool(await tel.in_air()) and p.relative_altitude_m > TAKEOFF_ALT_M - 0.05

        await until(at_altitude, 15.0, "takeoff to MIS_TAKEOFF_ALT")
        await until(hold_mode, 5.0, "HOLD after takeoff")

        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.start()

        async def offboard_mode() -> bool:
            return bool((await tel.flight_mode()).name == "OFFBOARD")

        await until(offboard_mode, 3.0, "OFFBOARD in heartbeat within 3 s")
        await offboard.set_velocity_ned(VelocityNedYaw(V_N, V_E, 0.0, 0.0))
        await asyncio.sleep(4.0 / SPEED)  # fly ~4 simulated seconds; MAVSDK streams meanwhile
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.3)
        await offboard.stop()

        await until(hold_mode, 3.0, "HOLD after Offboard.stop()")

        await action.land()

        async def landed() -> bool:
            return not await tel.in_air()

        await until(landed, 20.0, "landed")
        await action.disarm()

        async def disarmed() -> bool:
            return not await tel.armed()

        await until(disarmed, 5.0, "disarmed")
    finally:
        sdk.destroy()
        transport.close()
    return rec


def test_mavsdk_discovers_and_flies_px4_mock(mock_process: Any) -> None:
    base = free_base_port(1, extra=1)
    gcs = base + 80
    mock = mock_process("--base-port", str(base), "--gcs-port", str(gcs), "--speed", str(SPEED))
    rec = asyncio.run(within(fly(base, gcs), 100))
    assert mock.proc.poll() is None, "mock died during the flight"

    px4 = AUTOPILOTS["px4"]
    modes = [px4.heartbeat_mode(m) for m in rec.msgs if m.get_type() == "HEARTBEAT"]
    assert "OFFBOARD" in modes and "AUTO.TAKEOFF" in modes and "AUTO.LAND" in modes
    top = max(-m.z for m in rec.msgs if m.get_type() == "LOCAL_POSITION_NED")
    assert top == pytest.approx(TAKEOFF_ALT_M, abs=0.01)  # set through MAVSDK's param client

    # Simulated interval during which the echoed setpoint was (V_N, V_E).
    t_cmd = [
        m.time_boot_ms * 1e-3
        for m in rec.msgs
        if m.get_type() == "POSITION_TARGET_LOCAL_NED"
        and abs(m.vx - V_N) < 1e-6
        and abs(m.vy - V_E) < 1e-6
    ]
    assert len(t_cmd) >= 10, "velocity setpoint not echoed"
    t0, t1 = min(t_cmd) + 0.2, max(t_cmd) - 0.2
    samples = [
        (m.time_boot_ms * 1e-3, m.x, m.y)
        for m in rec.msgs
        if m.get_type() == "LOCAL_POSITION_NED" and t0 <= m.time_boot_ms * 1e-3 <= t1
    ]
    assert len(samples) > 50
    (ta, na, ea), (tb, nb, eb) = samples[0], samples[-1]
    dt = tb - ta
    assert dt > 2.0
    assert abs((nb - na) - V_N * dt) <= 0.05 * V_N * dt
    assert abs((eb - ea) - V_E * dt) <= 0.05 * V_E * dt
