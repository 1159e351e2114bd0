"""``python -m services.world``: the embedded simulator on the bus."""

from __future__ import annotations

import typer

from shared.cli import CHECK_HELP, CommandLine

cli = CommandLine(add_completion=False)


@cli.command()
def main(
    scenario: str = typer.Option(None, help="scenario name (eamp scenario list) or file path"),
    seed: int = typer.Option(None, help="random seed of the scenario draw"),
    mode: str = typer.Option(None, help="lockstep | realtime"),
    wait_for: str = typer.Option(
        None, help="comma-separated services to wait for before tick 0 (default controller)"
    ),
    command_timeout_s: float = typer.Option(
        None, help="lockstep: wall-clock wait for a command before the watchdog brakes, s"
    ),
    time_limit_s: float = typer.Option(
        None, help="override the episode time limit, sim s (EAMP_WORLD_EPISODE_TIME_LIMIT_S)"
    ),
    log_level: str = typer.Option(None, help="log level"),
    serve: bool = typer.Option(
        None, "--serve/--no-serve", help="run episodes on request (world/episode) until stopped"
    ),
    check: bool = typer.Option(
        False,
        "--check",
        help=CHECK_HELP,
    ),
) -> None:
    """World service. Every option also reads EAMP_WORLD_<NAME> (e.g. EAMP_WORLD_SCENARIO,
    EAMP_WORLD_WAIT_FOR='controller,trigger', EAMP_WORLD_START_TIMEOUT_S; --time-limit-s is
    EAMP_WORLD_EPISODE_TIME_LIMIT_S, --log-level also EAMP_LOG_LEVEL)."""
    from shared.plugins import load_plugins_or_exit

    load_plugins_or_exit()  # EAMP_PLUGINS: out-of-tree backends register before lookup
    from services.world.node import run_world
    from services.world.scenarios import ScenarioError, load_scenario
    from services.world.settings import WorldSettings
    from shared.runtime import run_service
    from shared.settings import print_checked, settings_or_exit

    overrides = {
        "scenario": scenario,
        "seed": seed,
        "mode": mode,
        "wait_for": wait_for,
        "command_timeout_s": command_timeout_s,
        "episode_time_limit_s": time_limit_s,
        "log_level": log_level,
        "serve": serve,
    }
    settings = settings_or_exit(WorldSettings, strict=check, **overrides)
    if check and settings.serve:  # its scenarios come with the requests
        print_checked("world", settings)
        return
    if settings.serve:  # episodes come as requests; each names its scenario
        from services.world.server import serve_episodes

        async def serving(bus, stop):
            await serve_episodes(settings, bus, stop)

        raise typer.Exit(run_service("world", settings.zenoh, serving, settings.log_level))
    try:
        load_scenario(settings.scenario)
    except ScenarioError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if check:
        print_checked("world", settings)
        return

    final = {}

    async def service(bus, stop):
        final["status"] = await run_world(settings, bus, stop)

    code = run_service("world", settings.zenoh, service, settings.log_level)
    status = final.get("status")
    if code == 0 and status is not None and status.reason.startswith("start timeout"):
        code = 3  # no episode was run: the services it waits for never came
    raise typer.Exit(code)


if __name__ == "__main__":
    cli()
