#!/usr/bin/env python3
"""An independent observer of a real autopilot (SITL), written with pymavlink.

It connects to a second MAVLink port of the autopilot (ArduCopter SITL's SERIAL1, TCP 5762),
asks for position and attitude telemetry, and records what the vehicle did — mode, armed,
height above home, local position and velocity — on its own, without trusting the bridge.

Protocol with the test (stdin/stdout, one JSON object per line):
  stdout, first line:  {"ready": true, "autopilot": N}   after the first HEARTBEAT
  stdin commands:      report | mark NAME | quit
  stdout on report:    {"report": {"samples": [[t, mode, armed, h, n, e, d, vn, ve, vd], ...],
                                   "texts": [[t, text], ...], "modes": [[t, mode], ...],
                                   "marks": [[t, NAME], ...]}}
t is seconds of wall time since the observer connected.
"""
import argparse
import json
import os
import queue
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--address", default="tcp:127.0.0.1:5762")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the first heartbeat")
    a = p.parse_args()
    deadline = time.monotonic() + a.timeout
    conn = None
    while conn is None:
        try:
            conn = mavutil.mavlink_connection(a.address, source_system=250, source_component=190, autoreconnect=True)
        except OSError:
            if time.monotonic() > deadline:
                print(json.dumps({"ready": False, "error": "cannot connect to %s" % a.address}), flush=True)
                return
            time.sleep(0.5)
    hb = conn.wait_heartbeat(timeout=max(1.0, deadline - time.monotonic()))
    if hb is None:
        print(json.dumps({"ready": False, "error": "no heartbeat on %s" % a.address}), flush=True)
        return
    t0 = time.monotonic()
    target = (hb.get_srcSystem(), hb.get_srcComponent())
    for msg_id, hz in ((33, 10.0), (32, 10.0), (30, 10.0), (1, 1.0)):
        conn.mav.command_long_send(target[0], target[1], 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
    cmds = queue.Queue()

    def reader():
        for line in sys.stdin:
            cmds.put(line.strip())
        cmds.put("quit")

    threading.Thread(target=reader, daemon=True).start()
    print(json.dumps({"ready": True, "autopilot": hb.autopilot}), flush=True)
    state = {"mode": hb.custom_mode, "armed": False, "h": None, "ned": None, "vel": None}
    samples, texts, modes, marks = [], [], [[0.0, hb.custom_mode]], []
    last_sample = -1.0
    while True:
        try:
            c = cmds.get_nowait()
            if c == "quit":
                return
            if c == "report":
                rep = {"samples": samples, "texts": texts, "modes": modes, "marks": marks}
                print(json.dumps({"report": rep}), flush=True)
            elif c.startswith("mark "):
                marks.append([round(time.monotonic() - t0, 3), c[5:]])
        except queue.Empty:
            pass
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is None:
            continue
        t = time.monotonic() - t0
        typ = m.get_type()
        if m.get_srcSystem() != target[0] or m.get_srcComponent() != target[1]:
            continue
        if typ == "HEARTBEAT":
            armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if m.custom_mode != state["mode"]:
                modes.append([round(t, 3), m.custom_mode])
            state["mode"], state["armed"] = m.custom_mode, armed
        elif typ == "GLOBAL_POSITION_INT":
            state["h"] = m.relative_alt / 1000.0
        elif typ == "LOCAL_POSITION_NED":
            state["ned"] = [m.x, m.y, m.z]
            state["vel"] = [m.vx, m.vy, m.vz]
        elif typ == "STATUSTEXT":
            texts.append([round(t, 3), m.text])
        if state["h"] is not None and state["ned"] is not None and t - last_sample >= 0.1:
            last_sample = t
            samples.append([round(t, 3), state["mode"], state["armed"], state["h"], *state["ned"], *state["vel"]])


if __name__ == "__main__":
    main()
