"""The vehicle side as a companion computer commanding an ArduSub autopilot over MAVLink.

Sans-IO: :class:`Companion` turns (body input, navigation state, autopilot time) into MAVLink
``common`` messages and the autopilot's messages into a navigation state and a status; it has
no socket and no clock of its own. :class:`AutopilotPlant` puts it behind the plant interface
:class:`vehicle_sim.vehicle.Vehicle` drives (``x``, ``nu``, ``lagged``, ``k``, ``j``, ``substeps``,
``h_s``, ``substep(u)``), over any ``link`` with ``send(msg)`` and ``recv(timeout_s) -> msg | None``
(pymavlink's, in :mod:`vehicle_sim.autopilot_link`).

Frames (docs/autopilot.md):

* The project's world frame is the horizontal plane of NED (x north, y east, heading = yaw,
  clockwise from north seen from above), so ArduSub's ``LOCAL_POSITION_NED`` x, y are x_m, y_m
  as they are, and ``ATTITUDE.yaw`` (wrapped to [-pi, pi]) is the heading, unwrapped here
  sample to sample so the heading stays continuous as the plant's is. No ENU anywhere on this
  path (ENU is only the Foxglove view's).
* The plan's input is body-frame (surge, sway, yaw rate). A setpoint is sent in
  ``MAV_FRAME_LOCAL_NED``: the NED velocity that covers, over the setpoint's interval h, the
  displacement the body input makes while the heading turns at the yaw rate (the exact
  integral of eq. 6, ``model.kinematics.step_exact``, divided by h), vz = 0 (depth held), and
  the yaw rate in rad/s (positive clockwise from above, as NED yaw). Type mask 1479 =
  position, acceleration and yaw ignored: velocity + yaw rate, ArduSub's velocity branch
  (``GCS_MAVLINK_Sub::handle_message``, ``ModeGuided::guided_set_velocity``).

Why explicit zeros matter: ArduSub zeroes a velocity setpoint 3 s after the last one
(``GUIDED_VEL_TIMEOUT_MS``), but it keeps a commanded yaw rate with no timeout
(``ModeAuto::set_yaw_rate``). So the companion's failsafe is an explicit zero setpoint
(velocity 0 and yaw rate 0, in GUIDED): velocity hold at zero, not position hold. It is sent
at once on entering failsafe and on every substep while the failsafe lasts, and once more when
the run ends. If the companion itself dies, only the autopilot's own failsafes stop a turning
vehicle: the pilot-input failsafe (FS_PILOT_INPUT = 2 disarms FS_PILOT_TIMEOUT after the last
MANUAL_CONTROL keep-alive) and the GCS failsafe (FS_GCS_ENABLE, heartbeats from SYSID_MYGCS).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stmpc.model.kinematics import planar_turn_integrals
from stmpc.model.scenario import Scenario

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported: MAVLink 2

from pymavlink.dialects.v20 import common as mav

__all__ = ["ARDUSUB_MODES", "GUIDED", "TYPE_MASK_VELOCITY_YAW_RATE", "AutopilotError",
           "AutopilotOptions",
           "AutopilotPlant", "AutopilotStatus", "Companion", "mean_ned_velocity",
           "wrap_pi"]

# ArduSub's Mode::Number (ArduSub/mode.h): HEARTBEAT.custom_mode
ARDUSUB_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 7: "CIRCLE",
                 9: "SURFACE", 16: "POSHOLD", 19: "MANUAL", 20: "MOTOR_DETECT", 21: "SURFTRAK"}
GUIDED = 4
# POSITION_TARGET_TYPEMASK: x|y|z ignore (7) + ax|ay|az ignore (448) + yaw ignore (1024)
TYPE_MASK_VELOCITY_YAW_RATE = (
    mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
assert TYPE_MASK_VELOCITY_YAW_RATE == 1479
NEUTRAL_THROTTLE = 500  # MANUAL_CONTROL.z: ArduSub reads 0..1000, 500 = neutral
HEARTBEAT_S = 1.0
KEEPALIVE_S = 0.5  # MANUAL_CONTROL at least this often while in control (FS_PILOT_TIMEOUT <= 3 s)


class AutopilotError(RuntimeError):
    """The autopilot stopped taking commands (disarmed, left GUIDED, went quiet): one line."""


def wrap_pi(angle: float) -> float:
    """``angle`` in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def mean_ned_velocity(heading_rad: float, u_body: np.ndarray, h_s: float) -> np.ndarray:
    """The NED velocity (vx north, vy east; m/s) whose displacement over ``h_s`` equals the one
    the body input (surge, sway, yaw rate) makes from ``heading_rad`` (eq. 6 integrated exactly,
    no disturbance): R(heading) [[S, -C], [C, S]] (surge, sway) / h."""
    big_s, big_c = planar_turn_integrals(float(u_body[2]), h_s)
    bx = big_s * float(u_body[0]) - big_c * float(u_body[1])
    by = big_c * float(u_body[0]) + big_s * float(u_body[1])
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return np.array([c * bx - s * by, s * bx + c * by]) / h_s


@dataclass
class AutopilotStatus:
    """What the companion knows of the autopilot, from its HEARTBEAT and STATUSTEXT."""

    heard: bool = False
    mode: int | None = None
    armed: bool = False
    system_status: int = 0
    texts: list[str] = field(default_factory=list)
    acks: dict[int, int] = field(default_factory=dict)  # command -> MAV_RESULT

    @property
    def mode_name(self) -> str:
        return "UNKNOWN" if self.mode is None else ARDUSUB_MODES.get(self.mode, str(self.mode))

    @property
    def in_control(self) -> bool:
        return self.armed and self.mode == GUIDED


class Companion:
    """Messages out and in (sans-IO). Times are the autopilot's ``time_boot_ms``.

    target_system, target_component : the autopilot's ids (ArduSub: 1, 1).
    keepalive : send the neutral MANUAL_CONTROL while in control (else FS_PILOT_INPUT must be
        0 on the autopilot, or it disarms FS_PILOT_TIMEOUT after the last pilot input).
    """

    def __init__(self, target_system: int = 1, target_component: int = 1,
                 keepalive: bool = True) -> None:
        self.target_system = target_system
        self.target_component = target_component
        self.keepalive = keepalive
        self.status = AutopilotStatus()
        self.heading_rad: float | None = None  # unwrapped
        self._pos: tuple[int, float, float] | None = None  # time_boot_ms, north, east
        self._yaw: tuple[int, float] | None = None
        self._vel_ned = (0.0, 0.0)
        self._yaw_rate = 0.0
        self.nav_time_ms = -1
        self.setpoints_sent = 0
        self.first_setpoint_ms: int | None = None
        self.last_setpoint_ms: int | None = None
        self.keepalives_sent = 0
        self.disarmed_at_ms: int | None = None
        self.left_guided_at_ms: int | None = None
        self._was_in_control = False

    # -- out ------------------------------------------------------------------------------
    def heartbeat(self) -> Any:
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                             mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mav.MAV_STATE_ACTIVE, 3)

    def manual_control(self) -> Any:
        """Neutral sticks, no button: counts as pilot input, commands nothing."""
        self.keepalives_sent += 1
        return mav.MAVLink_manual_control_message(self.target_system, 0, 0, NEUTRAL_THROTTLE,
                                                  0, 0)

    def setpoint(self, t_ms: int, heading_rad: float, u_body: np.ndarray, h_s: float) -> Any:
        """SET_POSITION_TARGET_LOCAL_NED for [t_ms, t_ms + h): velocity + yaw rate, LOCAL_NED.
        ``time_boot_ms`` carries the autopilot time of the navigation sample it answers."""
        v = mean_ned_velocity(heading_rad, u_body, h_s)
        self.setpoints_sent += 1
        now_ms = max(self.nav_time_ms, t_ms)  # the autopilot's clock as last heard
        if self.first_setpoint_ms is None:
            self.first_setpoint_ms = now_ms
        self.last_setpoint_ms = now_ms
        return mav.MAVLink_set_position_target_local_ned_message(
            t_ms & 0xFFFFFFFF, self.target_system, self.target_component,
            mav.MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW_RATE, 0.0, 0.0, 0.0,
            float(v[0]), float(v[1]), 0.0, 0.0, 0.0, 0.0, 0.0, float(u_body[2]))

    def command(self, command: int, *params: float) -> Any:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        return mav.MAVLink_command_long_message(self.target_system, self.target_component,
                                                command, 0, *p)

    def message_interval(self, message_id: int, interval_s: float) -> Any:
        """Ask for a message every ``interval_s`` (MAV_CMD_SET_MESSAGE_INTERVAL; ArduSub
        honours it per link, in place of the SR* stream rates)."""
        return self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id),
                            interval_s * 1e6)

    def arm(self) -> Any:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def set_guided(self) -> Any:
        return self.command(mav.MAV_CMD_DO_SET_MODE, float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                            float(GUIDED))

    # -- in -------------------------------------------------------------------------------
    def receive(self, msg: Any) -> bool:
        """One message from the autopilot; True when a new navigation sample is complete
        (LOCAL_POSITION_NED and ATTITUDE of one time_boot_ms)."""
        if msg.get_srcSystem() != self.target_system:
            return False
        kind = msg.get_type()
        st = self.status
        if kind == "HEARTBEAT" and msg.get_srcComponent() == self.target_component:
            st.heard = True
            st.mode = int(msg.custom_mode)
            st.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            st.system_status = int(msg.system_status)
            if self._was_in_control and not st.in_control:
                if not st.armed and self.disarmed_at_ms is None:
                    self.disarmed_at_ms = max(self.nav_time_ms, 0)
                elif st.armed and self.left_guided_at_ms is None:
                    self.left_guided_at_ms = max(self.nav_time_ms, 0)
            self._was_in_control = self._was_in_control or st.in_control
        elif kind == "STATUSTEXT":
            st.texts.append(str(msg.text).rstrip("\0"))
            del st.texts[:-20]
        elif kind == "COMMAND_ACK":
            st.acks[int(msg.command)] = int(msg.result)
        elif kind == "LOCAL_POSITION_NED":
            self._pos = (int(msg.time_boot_ms), float(msg.x), float(msg.y))
            self._vel_ned = (float(msg.vx), float(msg.vy))
        elif kind == "ATTITUDE":
            self._yaw = (int(msg.time_boot_ms), float(msg.yaw))
            self._yaw_rate = float(msg.yawspeed)
        else:
            return False
        if kind in ("LOCAL_POSITION_NED", "ATTITUDE") and self._pos and self._yaw and \
                self._pos[0] == self._yaw[0] and self._pos[0] > self.nav_time_ms:
            yaw = self._yaw[1]
            prev = self.heading_rad
            self.heading_rad = yaw if prev is None else prev + wrap_pi(yaw - prev)
            self.nav_time_ms = self._pos[0]
            return True
        return False

    def body_velocity(self, current: np.ndarray | None = None) -> np.ndarray:
        """The latest measured velocity through the water in the body frame (surge, sway,
        yaw rate): LOCAL_POSITION_NED's NED velocity (over ground, as the autopilot's EKF has
        it) less ``current`` (world frame, the vehicle's own estimate), rotated by the
        heading; ATTITUDE's yawspeed less the current's yaw part."""
        assert self.heading_rad is not None, "no navigation yet"
        cur = np.zeros(3) if current is None else np.asarray(current, dtype=float)
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        vn, ve = self._vel_ned[0] - cur[0], self._vel_ned[1] - cur[1]
        return np.array([c * vn + s * ve, -s * vn + c * ve, self._yaw_rate - cur[2]])

    def navigation(self) -> np.ndarray:
        """The latest navigation sample as the project's state [x_m, y_m, heading_rad]."""
        assert self._pos is not None and self.heading_rad is not None, "no navigation yet"
        return np.array([self._pos[1], self._pos[2], self.heading_rad])

    def lost_control(self) -> str | None:
        """One line if the autopilot took control away mid-mission, else None."""
        st = self.status
        last = f" (its last STATUSTEXT: {st.texts[-1]!r})" if st.texts else ""
        if self.disarmed_at_ms is not None:
            hint = ("" if self.keepalive else
                    "; the MANUAL_CONTROL keep-alive is off: set FS_PILOT_INPUT=0 or drop "
                    "--no-keepalive")
            return (f"autopilot disarmed at t={self.disarmed_at_ms / 1000:g} s in "
                    f"{st.mode_name}{last}{hint}")
        if self.left_guided_at_ms is not None:
            return (f"autopilot left GUIDED for {st.mode_name} at "
                    f"t={self.left_guided_at_ms / 1000:g} s{last}; stmpc no longer commands it")
        return None

    def summary(self) -> dict[str, Any]:
        span_ms = (self.last_setpoint_ms or 0) - (self.first_setpoint_ms or 0)
        rate = (self.setpoints_sent - 1) / (span_ms / 1000) if span_ms > 0 else 0.0
        return {"setpoints_sent": self.setpoints_sent,
                "setpoint_rate_hz": round(rate, 3),  # per second of autopilot time
                "mode": self.status.mode_name, "armed": self.status.armed,
                "keepalives_sent": self.keepalives_sent,
                "disarmed_at_ms": self.disarmed_at_ms, "left_guided_at_ms": self.left_guided_at_ms,
                "statustext": list(self.status.texts)}


class AutopilotPlant:
    """The autopilot as the plant a :class:`Vehicle` drives, one substep at a time.

    ``substep(u)`` sends the setpoint for [t, t + h) (t = the navigation sample in hand, h the
    scenario's substep), with the keep-alive and a heartbeat when due, then waits for the
    autopilot's navigation sample at or after t + h and returns it: the vehicle is paced by
    the autopilot's clock. ``stop()`` sends the zero setpoint (the failsafe's command).
    Body-frame setpoints only (``[vehicle] velocity_frame = "world"`` is refused).
    """

    world = False  # the setpoints are body-frame velocities

    def __init__(self, scenario: Scenario, link: Any, companion: Companion, *,
                 nav_timeout_s: float = 10.0, clock: Callable[[], float] | None = None) -> None:
        import time

        if scenario.vehicle.world:
            raise AutopilotError("a world-frame velocity loop is not built for the autopilot "
                                 "bridge: its setpoints are body-frame")
        self.scenario = scenario
        self.link = link
        self.companion = companion
        self.v_world = np.zeros(3)
        self.substeps = scenario.disturbance.substeps
        self.h_s = scenario.dt / self.substeps
        self.k = 0
        self.j = 0
        self.nav_timeout_s = nav_timeout_s
        self._clock = clock or time.monotonic
        self._last_beat = -math.inf
        self._last_keepalive = -math.inf
        self._last_hold = -math.inf
        self.adversary = None  # the simulated plant's hook; an autopilot has none
        self.last_alpha = np.zeros(3)
        self.max_clock_lag_ms = 0
        # a lagged vehicle class (the scenario's [vehicle]): its velocity is a state, sent
        # with each state and used by the current estimator; measured here, over ground
        self.lagged = scenario.vehicle.lagged
        self.current: Callable[[], np.ndarray] | None = None  # the vehicle's current estimate
        self.wait_navigation(0)
        self.t0_ms = companion.nav_time_ms
        self.x = companion.navigation()
        self.nu = companion.body_velocity()

    # -- the plant interface --------------------------------------------------------------
    @property
    def time_ms(self) -> int:
        """The vehicle's clock in autopilot time: where the next setpoint starts."""
        return self.t0_ms + round((self.k * self.substeps + self.j) * self.h_s * 1000)

    def substep(self, u: np.ndarray) -> np.ndarray:
        c = self.companion
        t_ms = self.time_ms
        self.housekeeping(force_keepalive=True)
        self.link.send(c.setpoint(t_ms, float(self.x[2]), np.asarray(u, dtype=float), self.h_s))
        self.j += 1
        if self.j == self.substeps:
            self.j = 0
            self.k += 1
        self.wait_navigation(self.time_ms)
        self.max_clock_lag_ms = max(self.max_clock_lag_ms, c.nav_time_ms - self.time_ms)
        self.x = c.navigation()
        self.nu = c.body_velocity(self.current() if self.current is not None else None)
        return self.x.copy()

    def step(self, u: np.ndarray) -> np.ndarray:
        self.substep(u)
        while self.j:
            self.substep(u)
        return self.x.copy()

    # -- the link -------------------------------------------------------------------------
    def housekeeping(self, force_keepalive: bool = False, hold: bool = False) -> None:
        """Heartbeat once a second, the keep-alive with each setpoint (and at least every
        KEEPALIVE_S while in control): call it whenever the vehicle waits. ``hold``: the
        vehicle is in failsafe; the zero setpoint goes out again every KEEPALIVE_S, stamped
        with the newest navigation sample (a stand-in in lockstep moves on with it: time
        does not stand still for a vehicle whose controller is gone)."""
        now = self._clock()
        c = self.companion
        if hold and now - self._last_hold >= KEEPALIVE_S:
            self._last_hold = now
            self.drain()
            self.link.send(c.setpoint(max(c.nav_time_ms, self.time_ms), float(self.x[2]),
                                      np.zeros(3), self.h_s))
        if now - self._last_beat >= HEARTBEAT_S:
            self._last_beat = now
            self.link.send(c.heartbeat())
        if c.keepalive and c.status.in_control and (
                force_keepalive or now - self._last_keepalive >= KEEPALIVE_S):
            self._last_keepalive = now
            self.link.send(c.manual_control())

    def drain(self) -> None:
        """Read what has arrived without waiting (status, texts)."""
        while (msg := self.link.recv(0.0)) is not None:
            self.companion.receive(msg)

    def wait_navigation(self, t_ms: int) -> None:
        """Until a navigation sample at or after ``t_ms`` is in hand (the newest one kept)."""
        c = self.companion
        deadline = self._clock() + self.nav_timeout_s
        while c.nav_time_ms < t_ms or c._pos is None:
            why = c.lost_control()
            if why is not None:
                raise AutopilotError(why)
            left = deadline - self._clock()
            if left <= 0:
                raise AutopilotError(f"no LOCAL_POSITION_NED + ATTITUDE at t >= {t_ms} ms from "
                                     f"system {c.target_system} within {self.nav_timeout_s} s")
            self.housekeeping()
            msg = self.link.recv(min(left, 0.2))
            if msg is not None:
                c.receive(msg)
        self.drain()  # the newest sample: a backlog would feed the vehicle stale states
        why = c.lost_control()
        if why is not None:
            raise AutopilotError(why)

    def stop(self) -> None:
        """The zero setpoint: velocity 0, yaw rate 0 (ArduSub keeps a yaw rate otherwise).
        Sent on every way out of a run."""
        if self.companion.nav_time_ms >= 0:
            self.link.send(self.companion.setpoint(self.time_ms, float(self.x[2]), np.zeros(3),
                                                   self.h_s))


@dataclass(frozen=True)
class AutopilotOptions:
    """``stmpc vehicle --autopilot URL``: how the companion reaches and commands the autopilot.

    sysid, compid : the companion's own ids (255 = ArduSub's default SYSID_MYGCS, so its
        heartbeats and keep-alive count for the GCS and pilot-input failsafes; 191 =
        MAV_COMP_ID_ONBOARD_COMPUTER).
    """

    url: str
    arm: bool = False
    keepalive: bool = True
    sysid: int = 255
    compid: int = 191
    target_system: int = 1
    target_component: int = 1
    wait_s: float = 30.0
    nav_timeout_s: float = 10.0
