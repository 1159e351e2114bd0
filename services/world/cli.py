"""``eamp scenario list`` and ``eamp scenario show NAME`` (summary + BEV picture)."""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(help="Scenarios of the embedded world.", no_args_is_help=True)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@app.command("list")
def list_cmd() -> None:
    """List the shipped scenarios with their descriptions."""
    from services.world.scenarios import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        n = len(sc.layouts)
        extra = f" ({n} variants)" if n > 1 else ""
        typer.echo(f"{name:<18} v{sc.version}  {sc.description}{extra}")


@app.command("show")
def show_cmd(
    name: str = typer.Argument(..., help="scenario name or file path"),
    seed: int = typer.Option(0, min=0, max=2**63 - 1, help="seed of the draw"),
    out: Path = typer.Option(
        None,
        help="BEV PNG path, or a folder to write it in (default: "
        "runs/scenarios/<name>-s<seed>.png)",
    ),
    at_s: float = typer.Option(0.0, min=0.0, help="advance the world this many sim seconds first"),
    camera: Path = typer.Option(None, help="also write the front camera image here (.png, .jpg)"),
    px_per_m: float = typer.Option(6.0, min=0.5, max=50.0, help="BEV resolution"),
) -> None:
    """Validate a scenario, print what one seed draws and write a bird's-eye PNG."""
    from PIL import Image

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
    typer.echo(f"{sc.name} v{sc.version} seed {seed}: {sc.description}")
    typer.echo(f"  source: {sc.source}")
    typer.echo(
        f"  layout: {world.instance.layout.name}  map: {road.name}, {road.length_m:.0f} m, "
        f"{len(road.lanes)} lanes, {len(road.sidewalks)} sidewalks, "
        f"{len(road.crosswalks)} crosswalks"
    )
    typer.echo(
        f"  route: {world.goal_s_m - world.start_s_m:.0f} m, lanes "
        f"{[n.lane for n in world.route_nodes]}, speed limit {world.speed_limit_mps} m/s, "
        f"time limit {sc.time_limit_s:.0f} s"
    )
    for a in world.agents:
        typer.echo(
            f"  #{a.id:<3} {a.name:<16} {a.cls.value:<12} {a.behaviour:<16} "
            f"s={a.s_m:6.1f} d={a.d_m:5.1f} v={a.speed_mps:4.1f} phase={a.phase}"
        )
    for r in world.anomalies:
        typer.echo(
            f"  anomaly {r.kind.value:<16} agent #{r.agent_id} {r.agent_name} "
            f"onset={r.onset_s} end={r.end_s}"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(world.render_bev(px_per_m=px_per_m)).save(out)
    typer.echo(f"  BEV written to {out}")
    if camera is not None:
        Image.fromarray(world.render_camera(640, 480)).save(camera)
        typer.echo(f"  camera written to {camera}")
