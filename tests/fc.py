"""A flight controller for the serve tests, on pymavlink (a real MAVLink implementation).

    fc.py URL        (udpin:127.0.0.1:0 or tcpin:127.0.0.1:0: any free port)

Prints `listening PORT` once its socket is bound, then every message it receives from
skyfix as a JSON line: {"t": seconds since the epoch at receipt, "type": ..., fields}.
It sends a HEARTBEAT every second as an autopilot (system 1, component 1) and, at 10 Hz,
ATTITUDE and GLOBAL_POSITION_INT with what stdin last said: lines of
`yaw_deg rel_alt_m vn_mps ve_mps` ("-" for a value it does not have); `att PITCH_DEG
ROLL_DEG` sets ATTITUDE's pitch (nose up) and roll (right wing down), 0 until then; `gnss
LAT LON H_ACC_M` adds a GPS_RAW_INT at 10 Hz. End of stdin stops it.
"""

import json
import math
import os
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

url = sys.argv[1]
m = mavutil.mavlink_connection(url, source_system=1, source_component=1, dialect="common")
port = (m.listen if url.startswith("tcpin") else m.port).getsockname()[1]
print(f"listening {port}", flush=True)

state = {"yaw": None, "alt": None, "vn": None, "ve": None, "gnss": None, "att": (0.0, 0.0)}
lock = threading.Lock()
out = threading.Lock()


def emit(obj):
    with out:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()


def num(s):
    return None if s == "-" else float(s)


def read_stdin():
    for line in sys.stdin:
        parts = line.split()
        with lock:
            if parts and parts[0] == "gnss":
                state["gnss"] = tuple(float(p) for p in parts[1:4])
            elif parts and parts[0] == "att":
                state["att"] = tuple(float(p) for p in parts[1:3])
            elif len(parts) == 4:
                state["yaw"], state["alt"], state["vn"], state["ve"] = map(num, parts)
    os._exit(0)


def send_loop():
    boot = time.monotonic()
    beat = 0.0
    while True:
        now = time.monotonic()
        ms = int((now - boot) * 1000)
        try:
            if now - beat >= 1.0:
                beat = now
                m.mav.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4
                )
            with lock:
                s = dict(state)
            if s["yaw"] is not None:
                yaw = math.radians(s["yaw"])
                yaw = math.atan2(math.sin(yaw), math.cos(yaw))
                pitch, roll = (math.radians(a) for a in s["att"])
                m.mav.attitude_send(ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
            if s["alt"] is not None or s["vn"] is not None:
                rel = int(round((s["alt"] or 0.0) * 1000))
                vx = int(round((s["vn"] or 0.0) * 100))
                vy = int(round((s["ve"] or 0.0) * 100))
                hdg = 65535 if s["yaw"] is None else int(round(s["yaw"] % 360 * 100)) % 36000
                m.mav.global_position_int_send(ms, 0, 0, rel, rel, vx, vy, 0, hdg)
            if s["gnss"] is not None:
                lat, lon, hacc = s["gnss"]
                m.mav.gps_raw_int_send(
                    int(time.time() * 1e6), 3, int(lat * 1e7), int(lon * 1e7), 0, 100, 100, 0, 0, 10,
                    h_acc=int(hacc * 1000),
                )
        except OSError:
            # udpin: nobody to send to until skyfix's first message arrives.
            pass
        time.sleep(0.1)


def clean(v):
    """`v` with NaN and infinities as null (JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    return v


def main():
    threading.Thread(target=read_stdin, daemon=True).start()
    threading.Thread(target=send_loop, daemon=True).start()
    while True:
        msg = m.recv_match(blocking=True, timeout=1.0)
        if msg is None or msg.get_type() == "BAD_DATA":
            continue
        d = msg.to_dict()
        d["t"] = time.time()
        d["type"] = msg.get_type()
        if d["type"] == "STATUSTEXT":
            d["text"] = msg.text
        emit(clean(d))


main()
