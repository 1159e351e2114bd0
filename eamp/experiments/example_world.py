"""A minimal outside world that replaces services/world (docs/replace-a-service.md, section 4).

A straight two-lane road, the robot from 0 m to a goal at 60 m, a slower car ahead in its
lane that brakes hard at 6 s and drives on; kinematics of its own. It builds the messages of
docs/protocol.md with ``shared.messages`` (validated before they are sent), sends them over
plain zenoh and measures the episode with ``services.world.metrics.EpisodeRecorder``.

    EAMP_ZENOH__CONNECT=tcp/127.0.0.1:7447 python -m eamp.experiments.example_world
"""

import json
import math
import os
import queue
import time

import zenoh

from services.world.metrics import Box, EpisodeRecorder, Onset, pair_geometry
from shared import messages as m
from shared.codec import DecodeError, decode, encode

NS = os.environ.get("EAMP_ZENOH__NAMESPACE", "eamp/robot0")
_RAW = os.environ.get("EAMP_ZENOH__CONNECT", "tcp/127.0.0.1:7447").strip()  # or a JSON list
CONNECT = json.loads(_RAW) if _RAW.startswith("[") else [e for e in _RAW.split(",") if e.strip()]
WAIT_FOR = set(os.environ.get("EAMP_WORLD_WAIT_FOR", "controller,trigger,strategy").split(","))
EP, DT, GOAL_M, LIMIT_S = "straight-brake-s0", 0.05, 60.0, 40.0  # DT: the SMPC's 20 Hz
TICK = {"dt_s": DT, "mode": "lockstep", "episode_id": EP}
EPISODE = {"episode_id": EP, "scenario": "straight-brake", "seed": 0}
SIZE = {"wheelbase_m": 1.0, "length_m": 1.6, "width_m": 0.9}  # your vehicle's, in every EgoState
CAR = {"y_m": 0.0, "yaw_rad": 0.0, "length_m": 4.5, "width_m": 1.8}  # the lead car, in lane y=0
PERCEIVED = {"id": 1, "cls": "car", "vy_mps": 0.0, "confidence": 0.95, **CAR}
FRAME = {"encoding": "rgb8", "width": 160, "height": 120, "data": bytes(160 * 120 * 3)}  # yours
ROUTE = [  # the robot's lane centre (y = 0); the road is y in [-1.75, 5.25]: two lanes
    m.RoutePoint(x_m=s, y_m=0.0, left_bound_m=5.25, right_bound_m=1.75, speed_limit_mps=4.5)
    for s in range(-5, int(GOAL_M) + 16)
]


def connect() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(CONNECT))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for _ in range(50):  # the router may still be starting
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            time.sleep(0.2)
    raise SystemExit(f"no Zenoh router at {CONNECT}: start one (eamp router)")


def alive(session: zenoh.Session) -> set[str]:
    """The services whose liveliness token ``{ns}/alive/{service}`` is up now."""
    replies = session.liveliness().get(f"{NS}/alive/*")
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok}


def command_for(cmds: queue.Queue, k: int, timeout_s: float = 60.0) -> m.ControlCommand | None:
    """Lockstep: tick k's command; None after ``timeout_s`` (this world then brakes)."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            cmd = decode(cmds.get(timeout=left), m.ControlCommand)
        except (queue.Empty, DecodeError):
            continue
        if cmd.tick == k and cmd.episode_id in (EP, ""):  # else stale, or of another episode
            return cmd
    return None


def main() -> None:
    session = connect()
    cmds, evs, decs = queue.Queue(), [], []  # events and decisions: for the metrics
    adds = {"control/cmd": cmds.put, "trigger/event": evs.append, "strategy/decision": decs.append}
    subs = [  # kept until the end
        session.declare_subscriber(f"{NS}/{key}", lambda s, add=add: add(s.payload.to_bytes()))
        for key, add in adds.items()
    ]
    t0 = time.monotonic()
    while not alive(session) >= WAIT_FOR:  # lockstep: tick 0 must find every service listening
        if time.monotonic() - t0 > 60.0:
            raise SystemExit(f"no liveliness token of {sorted(WAIT_FOR - alive(session))} in 60 s")
        time.sleep(0.1)

    def put(key: str, msg: m.Message) -> None:
        session.put(f"{NS}/{key}", encode(msg))

    def ego_at(k: int) -> m.EgoState:
        pose = {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": v, "steer_rad": steer}
        return m.EgoState(sim_time_s=k * DT, tick=k, **pose, **SIZE)

    x = y = yaw = v = steer = 0.0  # the robot: the centre of its footprint
    car_x, car_v, k, state, off_road, departures = 18.0, 3.0, 0, "", False, 0
    rec = EpisodeRecorder()
    put("episode/status", m.EpisodeStatus(sim_time_s=0.0, tick=0, state="running", **EPISODE))
    while not state:
        t = k * DT
        if k % 20 == 0:  # the route before tick 0's sensors, then every 1 s
            put("route", m.Route(sim_time_s=t, route_id="road", lane_width_m=3.5, points=ROUTE))
        car = m.TrackedObject(x_m=car_x, vx_mps=car_v, **PERCEIVED)
        sensors = {  # tick k's sensors, then the tick that says they are all out
            "sensors/camera/front": m.CameraFrame(sim_time_s=t, tick=k, **FRAME),
            "state/ego": ego_at(k),
            "perception/objects": m.ObjectList(sim_time_s=t, tick=k, objects=[car]),
            "world/tick": m.WorldTick(sim_time_s=t, tick=k, **TICK),
        }
        for key, msg in sensors.items():
            put(key, msg)
        rec.tick(ego_at(k), [Box(car_x, vx_mps=car_v, **CAR)])  # ground truth, for the metrics
        cmd = command_for(cmds, k)
        rec.command(cmd)  # None: no command came, the watchdog brakes for this tick
        cmd = cmd or m.ControlCommand(sim_time_s=t, tick=k, speed_mps=0.0, steer_rad=steer)
        # the step: speed rate-limited (+2 / -6 m/s²), steering (1.5 rad/s), a CoG bicycle
        v = min(max(v + min(max(cmd.speed_mps - v, -6.0 * DT), 2.0 * DT), 0.0), 6.0)
        steer += min(max(cmd.steer_rad - steer, -1.5 * DT), 1.5 * DT)
        beta = math.atan(math.tan(steer) / 2.0)
        x, y = x + v * math.cos(yaw + beta) * DT, y + v * math.sin(yaw + beta) * DT
        yaw += v * math.sin(beta) / (SIZE["wheelbase_m"] / 2.0) * DT
        braking = 6.0 <= t < 8.0  # the lead car brakes hard (stopped at 6.75 s), then drives on
        car_v = max(car_v - 4.0 * DT, 0.0) if braking else min(car_v + 1.0 * DT, 3.0)
        car_x, k = car_x + car_v * DT, k + 1
        out = y - 0.45 < -1.75 or y + 0.45 > 5.25  # the footprint left the road
        departures, off_road = departures + (out and not off_road), out
        clearance, _ = pair_geometry(Box(x, y, yaw, 1.6, 0.9), [Box(car_x, **CAR)])
        if clearance[0] <= 0.0:
            state, reason = "collision", "collision with the lead car"
        elif x >= GOAL_M or k * DT >= LIMIT_S:
            state, reason = ("success", "goal") if x >= GOAL_M else ("timeout", "time limit")
    rec.tick(ego_at(k), [Box(car_x, vx_mps=car_v, **CAR)])  # the final state
    events = [decode(b, m.TriggerEvent) for b in evs]
    decisions = [decode(b, m.StrategyDecision) for b in decs]
    onsets = [Onset("hard_brake:lead", 6.0, 6.75)]  # the scenario's anomaly: trigger delays
    metrics = rec.metrics(state, k * DT, events, decisions, onsets, road_departures=departures)
    end = {"reason": reason, "metrics": metrics, "ego": ego_at(k)}  # ego: the final state
    final = m.EpisodeStatus(sim_time_s=k * DT, tick=k, state=state, **EPISODE, **end)
    for _ in range(5):  # as ours does: the final status again while it lingers (0.5 s)
        put("episode/status", final)
        time.sleep(0.1)
    print(json.dumps({"state": state, "reason": reason, **metrics.model_dump()}))
    for sub in subs:
        sub.undeclare()
    session.close()


if __name__ == "__main__":
    main()
