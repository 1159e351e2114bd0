"""``python -m services.controller``: the semantic MPC service."""

from __future__ import annotations

from pathlib import Path

import typer

from shared.cli import CHECK_HELP, CommandLine

cli = CommandLine(add_completion=False)


@cli.command()
def main(
    solver: str = typer.Option(None, help="MPC solver: fatrop | fatrop_jit | ipopt | ipopt_jit"),
    rescue_solver: str = typer.Option(
        None, help="solver tried once after the primary fails, e.g. ipopt (default: none)"
    ),
    templates: Path = typer.Option(None, help="controller TOML with the strategy templates"),
    upstream: str = typer.Option(
        None,
        help="comma-separated lockstep participants to wait for (default trigger,strategy;"
        " '' for none)",
    ),
    hold_s: float = typer.Option(None, help="minimum hold of a strategy after its trigger, s"),
    lockstep_wait_s: float = typer.Option(None, help="wall-clock wait for a tick's inputs, s"),
    log_level: str = typer.Option(None, help="log level"),
    build_solver: bool = typer.Option(
        False,
        "--build-solver",
        help="build the solver (compiling and caching a *_jit one), print what was built, exit",
    ),
    check: bool = typer.Option(
        False,
        "--check",
        help=CHECK_HELP,
    ),
) -> None:
    """Controller service. Every option also reads EAMP_CONTROLLER_<NAME>
    (e.g. EAMP_CONTROLLER_SOLVER, EAMP_CONTROLLER_UPSTREAM='trigger,strategy')."""
    from shared.plugins import load_plugins_or_exit

    load_plugins_or_exit()  # EAMP_PLUGINS: out-of-tree backends register before lookup
    from services.controller.config import ConfigError
    from services.controller.node import build_mpc, run_controller
    from services.controller.settings import ControllerSettings
    from services.controller.solvers import UnknownSolverError
    from shared.runtime import run_service, setup_logging
    from shared.settings import print_checked, settings_or_exit

    overrides = {
        "solver": solver,
        "rescue_solver": rescue_solver,
        "templates": templates,
        "upstream": upstream,
        "hold_s": hold_s,
        "lockstep_wait_s": lockstep_wait_s,
        "log_level": log_level,
    }
    settings = settings_or_exit(ControllerSettings, strict=check, **overrides)
    setup_logging(settings.log_level)
    try:
        mpc = build_mpc(settings)  # the solver is built before the bus opens
    except (ConfigError, UnknownSolverError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if check:  # templates read, solver built
        print_checked("controller", settings)
        return
    if build_solver:
        from services.controller.jit import jit_cache_dir

        ocp = mpc.ocp
        where = f" (cache {jit_cache_dir()})" if ocp.solver_name.endswith("_jit") else ""
        rescue = f"; rescue {mpc.rescue.solver.name()}" if mpc.rescue is not None else ""
        typer.echo(
            f"solver {ocp.solver_name}: built {ocp.solver.name()}, "
            f"compiled={str(ocp.compiled).lower()}{where}{rescue}"
        )
        return

    async def service_main(bus, stop):
        await run_controller(bus, stop, settings, mpc)

    raise typer.Exit(run_service("controller", settings.zenoh, service_main, settings.log_level))


if __name__ == "__main__":
    cli()
