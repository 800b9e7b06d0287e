#!/usr/bin/env python3
"""A small flight-controller emulator written with pymavlink, an independent MAVLink 2
implementation, used by the aerodpo-bridge tests.

It answers like PX4 (OFFBOARD) or ArduPilot Copter (GUIDED), flies a point-mass vehicle
from the setpoints it receives, and checks the bridge's frames: signing, type_mask,
coordinate frame, addressing, setpoint and heartbeat rates, and the mode-switch order
(PX4: setpoints at > 2 Hz for > 1 s before OFFBOARD; ArduPilot: EKF origin before GUIDED
and arming when there is no GPS, take-off only armed in GUIDED).

ArduCopter behaviour modelled after its source (the source wins where they disagree):
  * LOITER takes its climb rate from the throttle stick (`ArduCopter/mode_loiter.cpp`,
    `Copter::get_pilot_desired_climb_rate()` in `Attitude.cpp`: THR_DZ 100 around mid-stick,
    PILOT_SPEED_UP / _DN 250 cm/s). SITL feeds RC at 50 Hz with the throttle at 1000 us
    (`AP_RCProtocol_UDP::set_default_pwm_input_values()`), so by default LOITER sinks at
    2.5 m/s and "hits the ground" (`--rc-throttle` sets the stick).
  * BRAKE (17) holds position and altitude with no pilot input (`mode_brake.cpp`).
  * GUIDED keeps a position target with no timeout; GUID_TIMEOUT (3 s) stops velocity
    targets only (`ModeGuided::get_timeout_ms()`).
  * MAV_CMD_NAV_TAKEOFF's altitude is above home (`ModeGuided::do_user_takeoff_start`);
    home moves to where the vehicle arms (`AP_Arming_Copter::arm()`); LOCAL_POSITION_NED is
    from the EKF origin, so home's `z` need not be 0 (`--ground-z`).
  * Arming needs a position estimate ("Need Position Estimate",
    `AP_Arming_Copter::mandatory_position_checks()`); until `--position-after` seconds the
    EKF_STATUS_REPORT flags lack one, SYS_STATUS's pre-arm health bit is clear and a
    "PreArm: ..." text repeats every 30 s. The FAILED COMMAND_ACK goes out at once; the
    "Arm: ..." STATUSTEXT is queued and follows it (`GCS::service_statustext()`).
  * With GPS (`--gps`) the EKF origin comes from the GPS, and SET_GPS_GLOBAL_ORIGIN is then
    ignored without any answer (`GCS_MAVLINK::set_ekf_origin()` refuses, the handler drops
    the result).

Protocol with the test (stdin/stdout, one JSON object per line):
  stdout, first line:  {"port": N, "device": PATH|null}   loopback port (udp/tcp) or pty (serial)
  stdin commands:      report | stop_heartbeat | start_heartbeat | silence | quit
  stdout on report:    {"report": {...}}

Time: the emulator's own clock is `time_scale` x wall time; time_boot_ms, the heartbeat
rate, telemetry rates and the autopilot timeouts all follow it, like a simulator running
faster than real time.
"""
import argparse
import json
import math
import os
import queue
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)
PX4_TAKEOFF = (4 << 16) | (2 << 24)
PX4_POSCTL = 3 << 16
APM_GUIDED, APM_LOITER, APM_LAND, APM_STABILIZE, APM_BRAKE = 4, 5, 9, 0, 17
SENSOR_PREARM_CHECK = 0x10000000
EKF_READY = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512
EKF_NO_POSITION = 1 | 2 | 4 | 128  # attitude and velocities, constant-position mode
GPS_ORIGIN = (-353632621, 1491652374, 584090)  # the GPS's origin (lat, lon 1e-7 deg; alt mm)

MASK_POS_YAW = 0x09F8
MASK_VEL_YAWRATE = 0x05C7
MASK_POS = 0x0DF8
ALLOWED_MASKS = {MASK_POS_YAW, MASK_VEL_YAWRATE, MASK_POS}


class mavpty(mavutil.mavfile):
    """A pseudo-terminal pair standing in for a UART: the bridge opens the slave as a
    serial port, the emulator reads and writes the master."""

    def __init__(self, source_system):
        import fcntl
        import tty
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        fl = fcntl.fcntl(self.master, fcntl.F_GETFL)
        fcntl.fcntl(self.master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self.device = os.ttyname(self.slave)
        mavutil.mavfile.__init__(self, self.master, self.device, source_system=source_system, source_component=1)

    def recv(self, n=None):
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, buf):
        try:
            os.write(self.master, buf)
        except (BlockingIOError, OSError):
            pass


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class Emulator:
    def __init__(self, args):
        self.a = args
        self.px4 = args.flavour == "px4"
        self.scale = args.time_scale
        self.t0 = time.monotonic()
        self.device = None
        if args.transport == "serial":
            self.conn = mavpty(args.sysid)
            self.device = self.conn.device
            self.port = 0
        else:
            addr = "udpin:127.0.0.1:0" if args.transport == "udp" else "tcpin:127.0.0.1:0"
            self.conn = mavutil.mavlink_connection(
                addr, source_system=args.sysid, source_component=1, dialect="ardupilotmega"
            )
            if args.transport == "udp":
                self.port = self.conn.port.getsockname()[1]
            else:
                self.port = self.conn.listen.getsockname()[1]
        self.conn.mav.robust_parsing = True
        self.bad_signature = 0
        self.bad_data = 0
        if args.sign_key:
            key = bytes.fromhex(args.sign_key)
            self.conn.setup_signing(key, sign_outgoing=not args.send_unsigned, allow_unsigned_callback=None, link_id=7)
        # Vehicle. The ground (and home, until arming) is at z = ground_z from the origin.
        self.pos = [0.0, 0.0, args.ground_z]
        self.vel = [0.0, 0.0, 0.0]
        self.yaw = 0.3
        self.armed = False
        self.mode = PX4_POSCTL if self.px4 else APM_STABILIZE
        self.origin = GPS_ORIGIN if (args.gps and not self.px4) else None
        self.home = list(self.pos)
        self.takeoff_alt = None
        self.pending_texts = []  # (send at sim time, severity, text)
        self.last_prearm_text = -1e9
        self.hit_ground = []
        # Setpoints.
        self.sp = None  # (kind, values, sim time)
        self.sp_times = []
        self.sp_frames = {}
        self.sp_masks = {}
        self.sp_signed = 0
        self.sp_unsigned = 0
        self.guided_stopped = False
        self.last_sp_t = None
        self.last_pos_sp = None
        self.max_h_step = 0.0
        self.max_v_step = 0.0
        self.z_range = [None, None]
        self.max_h_speed_sp = 0.0
        # Bridge heartbeats.
        self.hb_times = []
        self.hb_types = set()
        self.hb_signed = 0
        self.hb_unsigned = 0
        # Checks.
        self.violations = []
        self.events = []
        self.commands = []
        self.intervals = {}
        self.offboard_losses = 0
        self.drop = {}
        for spec in args.drop_acks or []:
            cmd, n = spec.split(":")
            self.drop[int(cmd)] = int(n)
        self.heartbeat_on = True
        self.silent = False
        self.last_hb = -1e9
        self.last_tel = -1e9
        self.last_slow = -1e9
        self.last_step = 0.0

    # -- time ---------------------------------------------------------------------------
    def now(self):
        return (time.monotonic() - self.t0) * self.scale

    def boot_ms(self):
        return int(self.now() * 1000) + 10_000

    def event(self, what):
        self.events.append([round(self.now(), 3), what])

    # -- sending ------------------------------------------------------------------------
    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        ap = mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_QUADROTOR, ap, base, self.mode,
            mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY,
        )

    def telemetry(self):
        t = self.boot_ms()
        self.conn.mav.local_position_ned_send(t, *self.pos, *self.vel)
        self.conn.mav.attitude_send(t, 0.0, 0.0, self.yaw, 0.0, 0.0, 0.0)

    def position_estimate(self):
        """ArduCopter's position_ok(): a GPS (or, without one, an origin) and the EKF settled."""
        if self.now() < self.a.position_after:
            return False
        return self.px4 or self.a.gps or self.origin is not None

    def slow_telemetry(self):
        self.conn.mav.system_time_send(0, self.boot_ms())
        ready = self.position_estimate()
        health = SENSOR_PREARM_CHECK if (ready or self.armed) else 0
        self.conn.mav.sys_status_send(
            SENSOR_PREARM_CHECK, SENSOR_PREARM_CHECK, health, 100, 16200, 100, 0, 0, 0, 0, 0, 0, 87
        )
        if not self.px4:
            self.conn.mav.ekf_status_report_send(EKF_READY if ready else EKF_NO_POSITION, 0.1, 0.1, 0.1, 0.1, 0.0)
            self.conn.mav.gps_raw_int_send(0, 3 if self.a.gps else 0, 0, 0, 0, 0, 0, 0, 0, 10 if self.a.gps else 0)
            if not ready and not self.armed and self.now() - self.last_prearm_text >= 30.0:
                self.last_prearm_text = self.now()
                self.queue_text("PreArm: Need Position Estimate", mavlink.MAV_SEVERITY_CRITICAL)

    def home_position(self):
        lat, lon, alt = self.origin if self.origin is not None else GPS_ORIGIN
        self.conn.mav.home_position_send(
            lat, lon, int(alt - self.home[2] * 1000), self.home[0], self.home[1], self.home[2],
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        )

    def queue_text(self, s, severity=mavlink.MAV_SEVERITY_WARNING, delay=0.05):
        """ArduPilot queues STATUSTEXT and sends it on a later GCS update, after any ACK."""
        self.pending_texts.append((self.now() + delay, severity, s))

    def send_pending_texts(self):
        due = [p for p in self.pending_texts if p[0] <= self.now()]
        self.pending_texts = [p for p in self.pending_texts if p[0] > self.now()]
        for _, severity, s in due:
            self.text(s, severity)

    def ack(self, cmd, result):
        self.conn.mav.command_ack_send(cmd, result)

    def text(self, s, severity=mavlink.MAV_SEVERITY_WARNING):
        self.conn.mav.statustext_send(severity, s.encode()[:50])

    # -- checks -------------------------------------------------------------------------
    def stream_warm(self):
        """PX4's rule: setpoints at > 2 Hz for > 1 s before OFFBOARD."""
        t = self.now()
        recent = [x for x in self.sp_times if x >= t - 1.0]
        return len(self.sp_times) > 0 and self.sp_times[0] <= t - 1.0 and len(recent) > 2 and \
            (self.last_sp_t is not None and t - self.last_sp_t < 0.5)

    def external(self):
        return self.mode == (PX4_OFFBOARD if self.px4 else APM_GUIDED)

    # -- receiving ----------------------------------------------------------------------
    def handle(self, m):
        typ = m.get_type()
        if typ == "BAD_DATA":
            reason = getattr(m, "reason", "")
            if "signature" in str(reason).lower():
                self.bad_signature += 1
            else:
                self.bad_data += 1
            return
        signed = bool(getattr(m, "_signed", False))
        if typ == "HEARTBEAT":
            self.hb_times.append(self.now())
            self.hb_types.add((m.type, m.autopilot))
            if signed:
                self.hb_signed += 1
            else:
                self.hb_unsigned += 1
        elif typ == "SET_POSITION_TARGET_LOCAL_NED":
            self.on_setpoint(m, signed)
        elif typ == "COMMAND_LONG":
            self.on_command(m)
        elif typ == "SET_GPS_GLOBAL_ORIGIN":
            if m.target_system != self.a.sysid:
                self.violations.append("SET_GPS_GLOBAL_ORIGIN to system %d" % m.target_system)
            if self.origin is not None and not self.px4:
                self.event("origin ignored")  # no ACK, no text: the handler drops the refusal
                return
            self.origin = (m.latitude, m.longitude, m.altitude)
            self.event("origin")
            self.conn.mav.gps_global_origin_send(m.latitude, m.longitude, m.altitude)

    def on_setpoint(self, m, signed):
        t = self.now()
        if not self.sp_times:
            self.event("stream_start")
        self.sp_times.append(t)
        self.last_sp_t = t
        self.sp_frames[m.coordinate_frame] = self.sp_frames.get(m.coordinate_frame, 0) + 1
        self.sp_masks[m.type_mask] = self.sp_masks.get(m.type_mask, 0) + 1
        if signed:
            self.sp_signed += 1
        else:
            self.sp_unsigned += 1
        if m.target_system != self.a.sysid or m.target_component != 1:
            self.violations.append("setpoint addressed to %d/%d" % (m.target_system, m.target_component))
        ok_frames = {1, 8} if self.px4 else {1, 7, 8, 9}
        if m.coordinate_frame not in ok_frames:
            self.violations.append("setpoint frame %d not accepted" % m.coordinate_frame)
            if not self.px4:
                self.guided_stopped = True  # ArduCopter stops guided control
            return
        if m.type_mask not in ALLOWED_MASKS:
            self.violations.append("setpoint type_mask 0x%04x" % m.type_mask)
            return
        if m.type_mask == MASK_VEL_YAWRATE:
            vals = (m.vx, m.vy, m.vz, m.yaw_rate)
            if m.coordinate_frame != 8:
                self.violations.append("velocity setpoint in frame %d" % m.coordinate_frame)
            kind = "vel"
        else:
            vals = (m.x, m.y, m.z, m.yaw)
            if m.coordinate_frame != 1:
                self.violations.append("position setpoint in frame %d" % m.coordinate_frame)
            kind = "pos"
        if not all(math.isfinite(v) for v in vals):
            self.violations.append("non-finite setpoint %r" % (vals,))
            return
        if kind == "pos":
            if self.last_pos_sp is not None:
                px, py, pz = self.last_pos_sp
                self.max_h_step = max(self.max_h_step, math.hypot(vals[0] - px, vals[1] - py))
                self.max_v_step = max(self.max_v_step, abs(vals[2] - pz))
            self.last_pos_sp = vals[:3]
            lo, hi = self.z_range
            self.z_range = [vals[2] if lo is None else min(lo, vals[2]), vals[2] if hi is None else max(hi, vals[2])]
        else:
            self.last_pos_sp = None
            self.max_h_speed_sp = max(self.max_h_speed_sp, math.hypot(vals[0], vals[1]))
        self.sp = (kind, vals, t)

    def on_command(self, m):
        cmd = m.command
        rec = {"command": cmd, "confirmation": m.confirmation, "t": round(self.now(), 3)}
        self.commands.append(rec)
        if m.target_system != self.a.sysid:
            self.violations.append("command %d to system %d" % (cmd, m.target_system))
        if self.silent:
            rec["result"] = "silent"
            return
        if self.drop.get(cmd, 0) > 0:
            self.drop[cmd] -= 1
            rec["result"] = "dropped"
            return
        r = self.run_command(m)
        rec["result"] = r
        self.ack(cmd, r)

    def run_command(self, m):
        cmd = m.command
        A = mavlink
        if cmd == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.intervals[int(m.param1)] = m.param2
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_REQUEST_MESSAGE:
            if int(m.param1) == 49 and self.origin is not None:
                self.conn.mav.gps_global_origin_send(*self.origin)
            if int(m.param1) == 242:
                self.home_position()
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_DO_SET_MODE:
            if self.px4:
                custom = (int(m.param2) << 16) | (int(m.param3) << 24)
            else:
                custom = int(m.param2)
            return self.set_mode(custom)
        if cmd == A.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 >= 0.5:
                if self.a.deny_arm:
                    self.text("PreArm: Hardware safety switch")
                    return A.MAV_RESULT_DENIED
                if not self.px4 and self.origin is None and not self.a.gps:
                    self.violations.append("arm before EKF origin")
                    self.queue_text("Arm: Need Position Estimate", mavlink.MAV_SEVERITY_CRITICAL)
                    return A.MAV_RESULT_FAILED
                if not self.position_estimate():
                    self.queue_text("Arm: Need Position Estimate", mavlink.MAV_SEVERITY_CRITICAL)
                    return A.MAV_RESULT_FAILED
                if self.px4 and self.mode == PX4_OFFBOARD and not self.stream_warm():
                    self.violations.append("arm in OFFBOARD without a warm stream")
                    return A.MAV_RESULT_TEMPORARILY_REJECTED
                self.armed = True
                self.home = list(self.pos)  # home moves to where the vehicle arms
                self.event("arm")
            else:
                self.armed = False
                self.event("disarm")
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_NAV_TAKEOFF:
            if self.px4:
                return A.MAV_RESULT_UNSUPPORTED  # the bridge takes off by setpoints on PX4
            if not (self.armed and self.mode == APM_GUIDED):
                self.violations.append("takeoff when not armed in GUIDED")
                return A.MAV_RESULT_FAILED
            if self.pos[2] < self.home[2] - 0.2:
                # Mode::do_user_takeoff refuses unless landed.
                self.event("takeoff refused: flying")
                return A.MAV_RESULT_FAILED
            self.takeoff_alt = m.param7  # above home
            self.event("takeoff %.1f" % m.param7)
            return A.MAV_RESULT_ACCEPTED
        if cmd == A.MAV_CMD_NAV_LAND:
            return self.set_mode(PX4_LAND if self.px4 else APM_LAND)
        return A.MAV_RESULT_UNSUPPORTED

    def set_mode(self, custom):
        A = mavlink
        if self.px4 and custom == PX4_OFFBOARD:
            if not self.stream_warm():
                self.violations.append("OFFBOARD requested before the stream ran > 2 Hz for > 1 s")
                self.text("Switching to Offboard is currently not possible")
                return A.MAV_RESULT_TEMPORARILY_REJECTED
        if not self.px4 and custom == APM_GUIDED and self.origin is None and not self.a.gps:
            self.violations.append("GUIDED requested before EKF origin")
            self.text("Mode change to GUIDED failed: requires position")
            return A.MAV_RESULT_FAILED
        self.mode = custom
        self.event("mode 0x%x" % custom)
        if not self.px4 and custom == APM_GUIDED:
            self.sp = None
        return A.MAV_RESULT_ACCEPTED

    # -- physics ------------------------------------------------------------------------
    def step(self, dt):
        t = self.now()
        # Autopilot loss behaviour.
        if self.px4 and self.mode == PX4_OFFBOARD and self.last_sp_t is not None and t - self.last_sp_t > 1.0:
            self.mode = PX4_LOITER  # COM_OF_LOSS_T = 1 s, then hold
            self.offboard_losses += 1
            self.event("offboard_loss")
        target_v = [0.0, 0.0, 0.0]
        yaw_rate = 0.0
        if not self.armed:
            self.vel = [0.0, 0.0, 0.0]
            return
        if self.mode == (PX4_LAND if self.px4 else APM_LAND):
            target_v = [0.0, 0.0, 1.0]
        elif not self.px4 and self.mode == APM_LOITER:
            target_v = [0.0, 0.0, -self.pilot_climb_rate()]
        elif not self.px4 and self.mode == APM_BRAKE:
            target_v = [0.0, 0.0, 0.0]
        elif not self.px4 and self.takeoff_alt is not None and self.mode == APM_GUIDED and self.sp is None:
            err = (self.home[2] - self.takeoff_alt) - self.pos[2]
            target_v = [0.0, 0.0, max(-1.0, min(1.0, 2.0 * err))]
        elif self.external() and self.sp is not None and not self.guided_stopped:
            kind, v, at = self.sp
            if kind == "pos":
                target_v = [2.0 * (v[i] - self.pos[i]) for i in range(3)]
                yaw_rate = max(-2.0, min(2.0, 4.0 * wrap(v[3] - self.yaw)))
            else:
                timeout = 1.0 if self.px4 else 3.0  # GUID_TIMEOUT
                if t - at < timeout:
                    c, s = math.cos(self.yaw), math.sin(self.yaw)
                    target_v = [v[0] * c - v[1] * s, v[0] * s + v[1] * c, v[2]]
                    yaw_rate = v[3]
        sp = math.sqrt(sum(x * x for x in target_v))
        if sp > 3.0 and not (not self.px4 and self.mode == APM_LOITER):
            target_v = [x * 3.0 / sp for x in target_v]
        self.vel = target_v
        for i in range(3):
            self.pos[i] += self.vel[i] * dt
        self.yaw = wrap(self.yaw + yaw_rate * dt)
        if self.pos[2] >= self.a.ground_z:
            if self.vel[2] > 1.0:
                # ArduPilot SITL's own words for a touchdown this hard.
                self.hit_ground.append(round(self.vel[2], 2))
                self.event("hit ground at %.2f m/s" % self.vel[2])
                self.queue_text("SIM Hit ground at %.2f m/s" % self.vel[2], mavlink.MAV_SEVERITY_INFO, 0.0)
            self.pos[2] = self.a.ground_z
            self.vel[2] = 0.0
            if self.mode in ((PX4_LAND,) if self.px4 else (APM_LAND, APM_LOITER)) and self.armed:
                self.armed = False
                self.event("landed")

    def pilot_climb_rate(self):
        """Copter::get_pilot_desired_climb_rate(): m/s up from the throttle stick."""
        control_in = max(0.0, min(1000.0, self.a.rc_throttle - 1000.0))
        mid, dz, speed = 500.0, 100.0, 2.5  # THR_DZ 100, PILOT_SPEED_UP / _DN 250 cm/s
        bottom, top = mid - dz, mid + dz
        if control_in < bottom:
            return speed * (control_in - bottom) / bottom
        if control_in > top:
            return speed * (control_in - top) / (1000.0 - top)
        return 0.0

    # -- report -------------------------------------------------------------------------
    def report(self):
        def rate(ts):
            if len(ts) < 2 or ts[-1] <= ts[0]:
                return 0.0
            return (len(ts) - 1) / (ts[-1] - ts[0])

        def max_gap(ts):
            return max((b - a for a, b in zip(ts, ts[1:])), default=0.0)

        return {
            "flavour": self.a.flavour,
            "violations": self.violations,
            "events": self.events,
            "commands": self.commands,
            "setpoints": {
                "count": len(self.sp_times),
                "rate_hz": rate(self.sp_times),
                "max_gap_s": max_gap(self.sp_times),
                "frames": {str(k): v for k, v in self.sp_frames.items()},
                "type_masks": {"0x%04x" % k: v for k, v in self.sp_masks.items()},
                "signed": self.sp_signed,
                "unsigned": self.sp_unsigned,
                "last_sim_t": self.last_sp_t,
                "max_horizontal_step_m": self.max_h_step,
                "max_vertical_step_m": self.max_v_step,
                "z_range_m": self.z_range,
                "max_horizontal_speed_mps": self.max_h_speed_sp,
            },
            "heartbeats": {
                "count": len(self.hb_times),
                "rate_hz": rate(self.hb_times),
                "types": sorted([list(x) for x in self.hb_types]),
                "signed": self.hb_signed,
                "unsigned": self.hb_unsigned,
            },
            "bad_signature": self.bad_signature,
            "bad_data": self.bad_data,
            "intervals": {str(k): v for k, v in self.intervals.items()},
            "offboard_losses": self.offboard_losses,
            "hit_ground_mps": self.hit_ground,
            "vehicle": {
                "home": self.home,
                "height_above_home": self.home[2] - self.pos[2],
                "position": self.pos,
                "yaw": self.yaw,
                "armed": self.armed,
                "mode": self.mode,
            },
            "sim_time_s": self.now(),
        }

    # -- main loop ----------------------------------------------------------------------
    def run(self):
        cmds = queue.Queue()

        def reader():
            for line in sys.stdin:
                cmds.put(line.strip())
            cmds.put("quit")

        threading.Thread(target=reader, daemon=True).start()
        print(json.dumps({"port": self.port, "device": self.device}), flush=True)
        hb_period = 1.0
        tel_period = 1.0 / self.a.telemetry_hz
        while True:
            try:
                while True:
                    c = cmds.get_nowait()
                    if c == "quit":
                        return
                    if c == "report":
                        print(json.dumps({"report": self.report()}), flush=True)
                    elif c == "stop_heartbeat":
                        self.heartbeat_on = False
                        self.event("heartbeat_off")
                    elif c == "start_heartbeat":
                        self.heartbeat_on = True
                        self.event("heartbeat_on")
                    elif c == "silence":
                        self.silent = True
                        self.event("silence")
            except queue.Empty:
                pass
            while True:
                try:
                    m = self.conn.recv_msg()
                except Exception as e:  # a transport hiccup is a finding, not a crash
                    self.bad_data += 1
                    m = None
                    if "Connection" in str(e):
                        time.sleep(0.01)
                if m is None:
                    break
                self.handle(m)
            t = self.now()
            dt = t - self.last_step
            if dt > 0:
                self.step(dt)
                self.last_step = t
            # Peer address known (UDP) or connection accepted (TCP) before sending.
            if self.a.transport == "udp":
                can_send = bool(getattr(self.conn, "clients", None)) or getattr(self.conn, "last_address", None)
            elif self.a.transport == "tcp":
                can_send = getattr(self.conn, "port", None) is not None
            else:
                can_send = bool(self.hb_times)  # a UART has no peer address: wait to hear the bridge
            if can_send and not self.silent:
                if self.heartbeat_on and t - self.last_hb >= hb_period:
                    self.heartbeat()
                    self.last_hb = t
                if t - self.last_tel >= tel_period:
                    self.telemetry()
                    self.last_tel = t
                if t - self.last_slow >= 1.0:
                    self.slow_telemetry()
                    self.last_slow = t
                self.send_pending_texts()
            time.sleep(0.002)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flavour", choices=["px4", "ardupilot"], required=True)
    p.add_argument("--transport", choices=["udp", "tcp", "serial"], default="udp")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--sign-key", help="64 hex digits: require signed frames, sign ours")
    p.add_argument("--send-unsigned", action="store_true", help="with --sign-key: verify incoming, send unsigned")
    p.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--telemetry-hz", type=float, default=30.0, help="LOCAL_POSITION_NED/ATTITUDE rate (sim time)")
    p.add_argument("--deny-arm", action="store_true", help="refuse arming with MAV_RESULT_DENIED")
    p.add_argument("--gps", action="store_true", help="ArduPilot: has GPS, which sets the EKF origin")
    p.add_argument("--rc-throttle", type=float, default=1000.0, help="RC throttle, us (SITL's default: 1000)")
    p.add_argument("--ground-z", type=float, default=0.0, help="the ground (home before arming), m down from the origin")
    p.add_argument("--position-after", type=float, default=0.0, help="seconds until the EKF has a position estimate")
    p.add_argument("--drop-acks", action="append", help="CMD:N - ignore the first N COMMAND_LONGs of CMD")
    Emulator(p.parse_args()).run()


if __name__ == "__main__":
    main()
