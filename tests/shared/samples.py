"""One valid sample of every wire message, for round-trip and fuzz tests."""

from __future__ import annotations

from shared import messages as m


def camera(tick: int = 3, size: int = 64) -> m.CameraFrame:
    return m.CameraFrame(
        sim_time_s=0.15, tick=tick, encoding="jpeg", width=320, height=240, data=b"\xff\xd8" * size
    )


def ego(tick: int = 3) -> m.EgoState:
    return m.EgoState(sim_time_s=0.15, tick=tick, x_m=1.5, y_m=-2.0, yaw_rad=0.1, speed_mps=3.2)


def samples() -> list[m.Message]:
    obj = m.TrackedObject(
        id=7,
        cls=m.ObjectClass.PEDESTRIAN,
        x_m=10.0,
        y_m=2.0,
        yaw_rad=1.57,
        vx_mps=0.0,
        vy_mps=-1.2,
        length_m=0.5,
        width_m=0.5,
        confidence=0.95,
    )
    pts = [
        m.RoutePoint(
            x_m=float(i), y_m=0.0, left_bound_m=5.25, right_bound_m=1.75, speed_limit_mps=4.5
        )
        for i in range(3)
    ]
    metrics = m.EpisodeMetrics(
        success=True,
        collision=False,
        timeout=False,
        min_ttc_s=1.8,
        ftime_s=33.0,
        tlen_m=112.4,
        svar_mps=1.4,
        strategies={"yield": 2},
        trigger_delays_s={"jaywalk": 0.4},
    )
    return [
        camera(),
        ego(),
        m.ObjectList(sim_time_s=0.15, tick=3, objects=[obj]),
        m.Route(sim_time_s=0.0, route_id="r1", lane_width_m=3.5, points=pts),
        m.WorldTick(sim_time_s=0.15, tick=3, dt_s=0.05, mode="lockstep", episode_id="e1"),
        m.TriggerEvent(
            sim_time_s=0.15,
            eval_id=1,
            raw=True,
            filtered=False,
            description="pedestrian stepping onto the road",
            policy="pcset",
            backend="compact",
            latency_ms=333.0,
        ),
        m.StrategyDecision(
            sim_time_s=0.5,
            strategy=m.Strategy.YIELD,
            confidence=0.9,
            rationale="pedestrian",
            backend="compact",
            latency_ms=1701.0,
            trigger_eval_id=1,
        ),
        m.ControlCommand(
            sim_time_s=0.15,
            tick=3,
            speed_mps=2.0,
            steer_rad=0.01,
            active_strategy=m.Strategy.YIELD,
            solve_ms=2.1,
        ),
        m.EpisodeStatus(
            sim_time_s=33.0,
            episode_id="e1",
            scenario="logistics-easy",
            seed=0,
            tick=660,
            state="success",
            metrics=metrics,
            ego=ego(660),
        ),
        m.LockstepAck(sim_time_s=0.15, service="trigger", tick=3, published=1),
        m.StrategyQuery(sim_time_s=0.15, image=camera(), ego=ego(), description="cut-in"),
        m.CameraRequest(sim_time_s=0.15, ticks=[1, 2, 3], episode_id="ep"),
        m.CameraFrames(sim_time_s=0.15, episode_id="ep", frames=[camera(2), camera(3)]),
        m.EpisodeRequest(
            sim_time_s=0.0,
            scenario="highway-brake",
            seed=3,
            episode_id="ep",
            time_limit_s=5.0,
            camera="query",
            wait_for=["controller", "trigger"],
        ),
    ]
