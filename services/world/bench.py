"""``eamp bench world``: step, render and headless real-time figures of the simulator."""

from __future__ import annotations

import json
import statistics
import sys
import time

import typer

BENCH_SCENARIO = {
    "name": "bench-30-agents",
    "description": "30 agents around the ego for the step benchmark",
    "perception_range_m": 60.0,
    "map": {
        "kind": "urban",
        "length_m": 160.0,
        "lanes_forward": 2,
        "lanes_backward": 1,
        "crosswalks_s_m": [60.0],
    },
    "ego": {"lane": 0, "start_s_m": 20.0, "route_length_m": 120.0, "speed_mps": 3.5},
    "agents": [
        {
            "name": "car-same",
            "cls": "car",
            "lane": 0,
            "s_m": 32.0,
            "count": 5,
            "spacing_m": 12.0,
            "speed_mps": 3.5,
            "behaviour": {"kind": "idm"},
        },
        {
            "name": "car-left",
            "cls": "car",
            "lane": 1,
            "s_m": 5.0,
            "count": 6,
            "spacing_m": 11.0,
            "speed_mps": 4.0,
            "behaviour": {"kind": "idm"},
        },
        {
            "name": "oncoming",
            "cls": "car",
            "lane": 2,
            "s_m": 100.0,
            "count": 5,
            "spacing_m": 14.0,
            "speed_mps": 4.0,
            "behaviour": {"kind": "idm"},
        },
        {
            "name": "walk-r",
            "cls": "pedestrian",
            "sidewalk": "right",
            "s_m": 10.0,
            "count": 5,
            "spacing_m": 9.0,
            "behaviour": {"kind": "walk"},
        },
        {
            "name": "walk-l",
            "cls": "pedestrian",
            "sidewalk": "left",
            "s_m": 70.0,
            "count": 4,
            "spacing_m": 9.0,
            "behaviour": {"kind": "walk", "direction": -1},
        },
        {
            "name": "cross",
            "cls": "pedestrian",
            "sidewalk": "right",
            "s_m": 60.0,
            "behaviour": {"kind": "crosswalk_cross"},
        },
        {
            "name": "scooter",
            "cls": "two_wheeler",
            "lane": 1,
            "s_m": 0.0,
            "count": 2,
            "spacing_m": 10.0,
            "speed_mps": 5.0,
            "behaviour": {"kind": "cut_in"},
        },
        {
            "name": "cargo",
            "cls": "unknown",
            "lane": 1,
            "s_m": 120.0,
            "behaviour": {"kind": "static"},
        },
        {
            "name": "slow",
            "cls": "car",
            "lane": 0,
            "s_m": 110.0,
            "speed_mps": 1.0,
            "behaviour": {"kind": "slow_traffic"},
        },
    ],
}


def _p50(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def run_bench(
    ticks: int = 400,
    renders: int = 100,
    scenario: str = "logistics-easy",
    speed_mps: float = 3.5,
    episode_ticks: int | None = None,
) -> dict[str, float | int | str]:
    """Measure the three figures (wall clock; ``*_cpu`` variants use process CPU time, which
    a busy machine inflates less). The worlds are seeded, so only the machine varies."""
    from services.world.autopilot import CautiousPursuit, PurePursuit
    from services.world.scenarios import Scenario, instantiate
    from services.world.sim import World

    sc = Scenario.model_validate(BENCH_SCENARIO)
    world = World(instantiate(sc, 0))
    n_agents = world.n
    driver = CautiousPursuit(world.route(), speed_mps)
    step_ms: list[float] = []
    step_cpu: list[float] = []
    print(f"step: {ticks} ticks, {n_agents} agents", file=sys.stderr)
    objects = world.perceive()
    for _ in range(ticks):
        if world.done:
            break
        cmd = driver.command_with_objects(world.ego_state(), objects)
        t0, c0 = time.perf_counter(), time.process_time()
        world.step(*cmd)
        objects = world.perceive()
        step_ms.append((time.perf_counter() - t0) * 1e3)
        step_cpu.append((time.process_time() - c0) * 1e3)
    world = World(instantiate(sc, 0))
    world.render_camera()  # builds the texture and ray tables once
    render_ms: list[float] = []
    raw_ms: list[float] = []
    print(f"render: {renders} frames at 320x240", file=sys.stderr)
    for _ in range(renders):
        world.step(speed_mps, 0.0)
        t0 = time.perf_counter()
        world.render_camera(320, 240)
        t1 = time.perf_counter()
        world.camera_frame(320, 240)
        t2 = time.perf_counter()
        raw_ms.append((t1 - t0) * 1e3)
        render_ms.append((t2 - t1) * 1e3)
    print(f"headless episode: {scenario} seed 0, fixed {speed_mps} m/s", file=sys.stderr)
    world = World.from_scenario(scenario, 0)
    pp = PurePursuit(world.route(), speed_mps)
    t0, c0 = time.perf_counter(), time.process_time()
    while not world.done and (episode_ticks is None or world.tick < episode_ticks):
        world.step(*pp.command(world.ego_state()))
        world.perceive()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    return {
        "agents": n_agents,
        "step_ticks": len(step_ms),
        "step_ms_p50": round(_p50(step_ms), 4),
        "step_cpu_ms_p50": round(_p50(step_cpu), 4),
        "step_goal_ms": 0.5,
        "render_ms_p50": round(_p50(render_ms), 3),
        "render_raw_ms_p50": round(_p50(raw_ms), 3),
        "render_goal_ms": 5.0,
        "realtime_factor": round(world.time_s / wall, 1),
        "realtime_factor_cpu": round(world.time_s / max(cpu, 1e-9), 1),
        "realtime_goal": 50.0,
        "episode_sim_s": round(world.time_s, 2),
        "episode_outcome": world.outcome.state,
    }


def bench_world(
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    ticks: int = typer.Option(400, min=1, help="ticks for the step figure"),
    renders: int = typer.Option(100, min=1, help="frames for the render figure"),
) -> None:
    """Simulator speed: step (physics + perception, 30 agents), camera render, real-time factor."""
    res = run_bench(ticks, renders)
    if json_out:
        print(json.dumps(res))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="eamp bench world")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("goal", justify="right")
    table.add_row("step_ms_p50 (physics+perception, 30 agents)", f"{res['step_ms_p50']}", "<= 0.5")
    table.add_row("render_ms_p50 (320x240 JPEG frame)", f"{res['render_ms_p50']}", "<= 5")
    table.add_row("render_raw_ms_p50 (RGB only)", f"{res['render_raw_ms_p50']}", "")
    table.add_row("step_cpu_ms_p50 (process CPU time)", f"{res['step_cpu_ms_p50']}", "")
    table.add_row("realtime_factor (headless episode)", f"{res['realtime_factor']}", ">= 50")
    table.add_row("realtime_factor_cpu", f"{res['realtime_factor_cpu']}", "")
    Console().print(table)
