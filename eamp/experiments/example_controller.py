"""A minimal outside controller that replaces services/controller (docs/replace-a-service.md).

It uses only ``zenoh`` and ``msgpack`` (no EAMP import), to show that the wire protocol of
docs/protocol.md is enough: pure-pursuit steering along the route, speed limited by anything
in the corridor ahead, one ``ControlCommand`` per ``WorldTick`` in lockstep.

    EAMP_ZENOH__CONNECT='["tcp/127.0.0.1:7447"]' python -m eamp.experiments.example_controller
"""

import json
import math
import os
import queue
import signal
import threading
import time

import msgpack
import zenoh

NS = os.environ.get("EAMP_ZENOH__NAMESPACE", "eamp/robot0")
_RAW = os.environ.get("EAMP_ZENOH__CONNECT", "tcp/127.0.0.1:7447").strip()  # or a JSON list
CONNECT = json.loads(_RAW) if _RAW.startswith("[") else [e for e in _RAW.split(",") if e.strip()]


def unpack(sample: zenoh.Sample) -> dict:
    return msgpack.unpackb(sample.payload.to_bytes(), raw=False)


def steer_and_speed(ego: dict, route: dict, objects: list[dict]) -> tuple[float, float]:
    """Pure pursuit to the route point ~lookahead ahead; slow down for the corridor ahead."""
    pts = route["points"]
    x, y, yaw, v = ego["x_m"], ego["y_m"], ego["yaw_rad"], ego["speed_mps"]
    i = min(range(len(pts)), key=lambda j: (pts[j]["x_m"] - x) ** 2 + (pts[j]["y_m"] - y) ** 2)
    lookahead = max(3.0, 1.2 * v)
    j, run = i, 0.0
    while j + 1 < len(pts) and run < lookahead:
        run += math.dist((pts[j]["x_m"], pts[j]["y_m"]), (pts[j + 1]["x_m"], pts[j + 1]["y_m"]))
        j += 1
    alpha = math.atan2(pts[j]["y_m"] - y, pts[j]["x_m"] - x) - yaw
    steer = math.atan2(2.0 * ego["wheelbase_m"] * math.sin(alpha), max(run, 1e-3))
    speed = pts[i]["speed_limit_mps"]
    c, s = math.cos(yaw), math.sin(yaw)
    for o in objects:
        ahead = c * (o["x_m"] - x) + s * (o["y_m"] - y)  # in the ego frame
        left = -s * (o["x_m"] - x) + c * (o["y_m"] - y)
        if 0.0 < ahead < 20.0 and abs(left) < 0.5 * (ego["width_m"] + o["width_m"]) + 0.6:
            gap = ahead - 0.5 * (ego["length_m"] + o["length_m"])
            speed = min(speed, max(0.0, 0.8 * (gap - 2.0)))
    return max(-0.5, min(0.5, steer)), speed


def main() -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(CONNECT))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for attempt in range(50):  # the router may still be starting
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError:
            if attempt == 49:
                raise SystemExit(f"no Zenoh router at {CONNECT}: start one (eamp router)") from None
            time.sleep(0.2)

    ticks = queue.Queue()  # WorldTick payloads, in order
    egos, objs, route = {}, {}, {}
    changed = threading.Condition()

    def keep(store):
        def on_sample(sample):
            msg = unpack(sample)
            with changed:
                store[msg["tick"]] = msg
                changed.notify_all()

        return on_sample

    def on_route(sample):
        with changed:
            route["now"] = unpack(sample)
            changed.notify_all()

    subs = [
        session.declare_subscriber(f"{NS}/world/tick", lambda s: ticks.put(unpack(s))),
        session.declare_subscriber(f"{NS}/state/ego", keep(egos)),
        session.declare_subscriber(f"{NS}/perception/objects", keep(objs)),
        session.declare_subscriber(f"{NS}/route", on_route),
    ]
    # the world starts an episode once it sees this token (it waits for "controller")
    token = session.liveliness().declare_token(f"{NS}/alive/controller")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        while not stop.is_set():
            try:
                tick = ticks.get(timeout=0.2)
            except queue.Empty:
                continue
            k = tick["tick"]

            def ready(k=k):
                return k in egos and k in objs and "now" in route

            with changed:  # lockstep: tick k's ego and objects, and a route
                changed.wait_for(ready, timeout=5.0)
                ego, obj, rt = egos.get(k), objs.get(k), route.get("now")
            if ego is None or rt is None:
                continue  # the world's watchdog brakes for this tick
            steer, speed = steer_and_speed(ego, rt, (obj or {"objects": []})["objects"])
            # the episode id lets a long-lived world tell a late command of the last one
            cmd = {
                "sim_time_s": ego["sim_time_s"],
                "tick": k,
                "episode_id": tick.get("episode_id", ""),
            }
            cmd.update(speed_mps=speed, steer_rad=steer)  # other fields have defaults
            if obj is None:  # went on without tick k's objects: the episode must say so
                cmd["lockstep_gaps"] = ["objects"]
            session.put(f"{NS}/control/cmd", msgpack.packb(cmd, use_bin_type=True))
            for store in (egos, objs):  # forget old ticks
                for old in [t for t in store if t < k - 50]:
                    del store[old]
    finally:
        token.undeclare()
        for sub in subs:
            sub.undeclare()
        session.close()


if __name__ == "__main__":
    main()
