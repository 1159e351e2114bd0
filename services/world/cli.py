"""``eamp scenario list`` and ``eamp scenario show NAME`` (summary + BEV picture)."""

from __future__ import annotations

from pathlib import Path

import typer

from shared.cli import HelpedTyper, check_seed

app = HelpedTyper(help="Scenarios of the embedded world.", no_args_is_help=True)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


JSON_HELP = "print one JSON object on stdout instead of the text"


@app.command("list")
def list_cmd(json_out: bool = typer.Option(False, "--json", help=JSON_HELP)) -> None:
    """List the shipped scenarios with their descriptions."""
    from eamp.figures import json_line
    from services.world.scenarios import list_scenarios, load_scenario

    rows = []
    for name in list_scenarios():
        sc = load_scenario(name)
        rows.append(
            {
                "name": name,
                "version": sc.version,
                "description": sc.description,
                "variants": len(sc.layouts),
            }
        )
    if json_out:
        typer.echo(json_line({"scenarios": rows}), nl=False)
        return
    for r in rows:
        extra = f" ({r['variants']} variants)" if r["variants"] > 1 else ""
        typer.echo(f"{r['name']:<18} v{r['version']}  {r['description']}{extra}")


@app.command("show")
def show_cmd(
    name: str = typer.Argument(..., help="scenario name or file path"),
    seed: int = typer.Option(0, callback=check_seed, help="seed of the draw"),
    out: Path = typer.Option(
        None,
        help="BEV PNG path, or a folder to write it in (default: "
        "runs/scenarios/<name>-s<seed>.png)",
    ),
    at_s: float = typer.Option(0.0, min=0.0, help="advance the world this many sim seconds first"),
    camera: Path = typer.Option(None, help="also write the front camera image here (.png, .jpg)"),
    px_per_m: float = typer.Option(6.0, min=0.5, max=50.0, help="BEV resolution"),
    json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Validate a scenario, print what one seed draws and write a bird's-eye PNG."""
    from PIL import Image

    from eamp.figures import json_line
    from services.world.autopilot import PurePursuit
    from services.world.scenarios import ScenarioError
    from services.world.sim import World

    stem = f"{Path(name).stem}-s{seed}.png"
    out = out or Path("runs", "scenarios", stem)
    if out.is_dir():
        out = out / stem
    for opt, path in (("--out", out), ("--camera", camera)):
        if path is not None and path.suffix.lower() not in IMAGE_SUFFIXES:
            typer.echo(
                f"error: {opt} {path}: give a folder or a file ending in "
                f"{', '.join(IMAGE_SUFFIXES)}",
                err=True,
            )
            raise typer.Exit(2)
    try:
        world = World.from_scenario(name, seed)
    except ScenarioError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    sc = world.scenario
    pp = PurePursuit(world.route(), 3.5)
    while world.time_s < at_s - 1e-9 and not world.done:
        world.step(*pp.command(world.ego_state()))
    road = world.road
    draw = {
        "scenario": sc.name,
        "version": sc.version,
        "seed": seed,
        "description": sc.description,
        "source": str(sc.source),
        "at_s": world.time_s,
        "layout": world.instance.layout.name,
        "map": {
            "name": road.name,
            "length_m": road.length_m,
            "lanes": len(road.lanes),
            "sidewalks": len(road.sidewalks),
            "crosswalks": len(road.crosswalks),
        },
        "route": {
            "length_m": world.goal_s_m - world.start_s_m,
            "lanes": [n.lane for n in world.route_nodes],
            "speed_limit_mps": world.speed_limit_mps,
            "time_limit_s": sc.time_limit_s,
        },
        "agents": [
            {
                "id": a.id,
                "name": a.name,
                "class": a.cls.value,
                "behaviour": a.behaviour,
                "s_m": a.s_m,
                "d_m": a.d_m,
                "speed_mps": a.speed_mps,
                "phase": a.phase,
            }
            for a in world.agents
        ],
        "anomalies": [
            {
                "kind": r.kind.value,
                "agent_id": r.agent_id,
                "agent_name": r.agent_name,
                "onset_s": r.onset_s,
                "end_s": r.end_s,
            }
            for r in world.anomalies
        ],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(world.render_bev(px_per_m=px_per_m)).save(out)
    draw["bev"] = str(out)
    if camera is not None:
        Image.fromarray(world.render_camera(640, 480)).save(camera)
        draw["camera"] = str(camera)
    if json_out:
        typer.echo(json_line(draw), nl=False)
        return
    _print_draw(draw)


def _print_draw(d: dict) -> None:
    m, r = d["map"], d["route"]
    typer.echo(f"{d['scenario']} v{d['version']} seed {d['seed']}: {d['description']}")
    typer.echo(f"  source: {d['source']}")
    typer.echo(
        f"  layout: {d['layout']}  map: {m['name']}, {m['length_m']:.0f} m, "
        f"{m['lanes']} lanes, {m['sidewalks']} sidewalks, {m['crosswalks']} crosswalks"
    )
    typer.echo(
        f"  route: {r['length_m']:.0f} m, lanes {r['lanes']}, speed limit "
        f"{r['speed_limit_mps']} m/s, time limit {r['time_limit_s']:.0f} s"
    )
    for a in d["agents"]:
        typer.echo(
            f"  #{a['id']:<3} {a['name']:<16} {a['class']:<12} {a['behaviour']:<16} "
            f"s={a['s_m']:6.1f} d={a['d_m']:5.1f} v={a['speed_mps']:4.1f} phase={a['phase']}"
        )
    for x in d["anomalies"]:
        typer.echo(
            f"  anomaly {x['kind']:<16} agent #{x['agent_id']} {x['agent_name']} "
            f"onset={x['onset_s']} end={x['end_s']}"
        )
    typer.echo(f"  BEV written to {d['bev']}")
    if "camera" in d:
        typer.echo(f"  camera written to {d['camera']}")
