"""``python -m services.strategy``: the REST server and the Zenoh node in one event loop."""

from __future__ import annotations

import asyncio
import logging
import signal
from pathlib import Path
from typing import Any

import typer

from shared.cli import CommandLine

cli = CommandLine(add_completion=False, help=__doc__)
log = logging.getLogger("eamp.strategy")


async def serve_all(settings: Any, bus: Any, stop: asyncio.Event, sock: Any = None) -> None:
    """Serve HTTP (and, with a bus, the node) until ``stop`` is set or the server exits.

    ``sock``: a socket already bound to the HTTP address (so a busy port is reported before
    anything starts); None binds ``settings.host:settings.port`` here.
    """
    from services.strategy.engine import StrategyEngine
    from services.strategy.main import create_app
    from services.strategy.node import StrategyNode
    from services.strategy.server import make_server, only_local

    engine = StrategyEngine(settings)
    app = create_app(settings, engine)
    server = make_server(app, settings.host, settings.port, settings.log_level)
    if settings.api_token is None and not only_local(settings.host):
        log.warning(
            "http on %s with no API token: anyone who reaches this address is served "
            "(set EAMP_API_TOKEN to require 'Authorization: Bearer <token>')",
            settings.host,
        )
    node_task = loaded_task = None
    if bus is not None:
        node = StrategyNode(bus, engine, settings)
        node_task = asyncio.create_task(node.run(stop))
        loaded = bus.hold_alive()  # the world must not start while the backends load

        async def release_when_loaded() -> None:
            try:
                await engine.wait_started()
                if settings.require_ready and not engine.ready:
                    failed.append(engine.readiness()["reason"] or "not loaded")
            except Exception as exc:  # never a service that holds its token back for good
                failed.append(f"{type(exc).__name__}: {exc}")
            if failed:
                stop.set()  # never announced: nobody starts an episode on it
                return
            loaded.set()

        failed: list[str] = []
        loaded_task = asyncio.create_task(release_when_loaded())
    if sock is not None:  # uvicorn does not say it for a socket it was given
        from services.strategy.server import socket_url
        from shared.runtime import log_event

        log_event(
            log, "http listening", url=socket_url(sock), metrics=f"{socket_url(sock)}/metrics"
        )
    server_task = asyncio.create_task(server.serve(sockets=[sock] if sock is not None else None))
    stopper = asyncio.create_task(stop.wait())
    await asyncio.wait({server_task, stopper}, return_when=asyncio.FIRST_COMPLETED)
    server.should_exit = True
    stop.set()
    await server_task
    if loaded_task is not None:
        loaded_task.cancel()
    if node_task is not None:
        await node_task
    if bus is not None and failed:
        from shared.runtime import ServiceFailedError

        raise ServiceFailedError(
            f"backend {settings.backend!r} not loaded: {failed[0]} "
            "(EAMP_STRATEGY_REQUIRE_READY: this run needs it)"
            if settings.require_ready
            else f"the service could not start: {failed[0]}"
        )


def _run_without_bus(settings: Any, sock: Any) -> int:
    from shared.runtime import setup_logging

    setup_logging(settings.log_level)

    async def amain() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve_all(settings, None, stop, sock)

    asyncio.run(amain())
    return 0


def _check(settings: Any) -> int:
    """``--check``: load every backend as the service would; 2 if one did not."""
    from services.strategy.engine import StrategyEngine
    from shared.runtime import setup_logging
    from shared.settings import print_checked

    setup_logging(settings.log_level)

    async def load() -> list[dict[str, Any]]:
        engine = StrategyEngine(settings)
        await engine.start()
        try:
            return engine.readiness()["backends"]
        finally:
            await engine.stop()

    backends = asyncio.run(load())
    failed = [b for b in backends if not b["loaded"]]
    for b in failed:
        typer.echo(
            f"error: strategy service: backend {b['name']!r} not loaded: {b['error']}", err=True
        )
    if failed:
        return 2
    print_checked("strategy", settings, backends=backends)
    return 0


@cli.command()
def main(
    host: str = typer.Option(None, help="HTTP bind address (default 127.0.0.1)."),
    port: int = typer.Option(None, help="HTTP port (default 8000)."),
    backend: str = typer.Option(None, help="Backend: compact, hf-lora or teacher."),
    fallback: str = typer.Option(None, help="A backend name, 'keep' or 'none'."),
    checkpoint: Path = typer.Option(
        None, help="compact: student checkpoint file (EAMP_STRATEGY_CHECKPOINT_PATH)."
    ),
    model_path: Path = typer.Option(None, help="hf-lora: local VLM directory."),
    adapter_path: Path = typer.Option(None, help="hf-lora: PEFT adapter directory."),
    latency_profile: str = typer.Option(None, help="measured or paper."),
    bus: bool = typer.Option(
        None, "--bus/--no-bus", help="Run the Zenoh node (default on; EAMP_STRATEGY_BUS)."
    ),
    log_level: str = typer.Option(None, help="Log level (default INFO)."),
    check: bool = typer.Option(
        False,
        "--check",
        help="Check the options and environment, load the backends, print the settings and "
        "each backend as JSON and exit (no bus, no port; exit 2 if one did not load).",
    ),
) -> None:
    """Serve POST /v1/strategy and answer trigger edges on the bus.

    Every option is also an EAMP_STRATEGY_<NAME> variable (--checkpoint is
    EAMP_STRATEGY_CHECKPOINT_PATH; EAMP_API_TOKEN is the bearer token); options given here win.
    """
    from shared.plugins import load_plugins_or_exit

    load_plugins_or_exit()  # EAMP_PLUGINS: out-of-tree backends register before lookup
    from services.strategy.config import StrategySettings
    from shared.runtime import run_service

    overrides = {
        "host": host,
        "port": port,
        "backend": backend,
        "fallback": fallback,
        "checkpoint_path": checkpoint,
        "model_path": model_path,
        "adapter_path": adapter_path,
        "latency_profile": latency_profile,
        "log_level": log_level,
        "bus": bus,  # None: EAMP_STRATEGY_BUS or the default (on)
    }
    from services.strategy.engine import check_names
    from shared.settings import build_settings

    try:
        settings = build_settings(StrategySettings, strict=check, **overrides)
        check_names(settings)
    except (KeyError, ValueError) as exc:  # SettingsError is a ValueError
        typer.echo(f"error: strategy service: bad configuration: {exc}", err=True)
        raise typer.Exit(2) from None
    if check:
        raise typer.Exit(_check(settings))
    from services.strategy.server import bind_socket

    try:
        sock = bind_socket(settings.host, settings.port)
    except OSError as exc:  # port in use, address not local, ...
        typer.echo(
            f"error: strategy service: cannot listen on {settings.host}:{settings.port} "
            f"(EAMP_STRATEGY_HOST/EAMP_STRATEGY_PORT): {exc}",
            err=True,
        )
        raise typer.Exit(2) from None
    if not settings.bus:
        raise typer.Exit(_run_without_bus(settings, sock))

    async def service_main(b: Any, stop: asyncio.Event) -> None:
        await serve_all(settings, b, stop, sock)

    raise typer.Exit(run_service("strategy", settings.zenoh, service_main, settings.log_level))


if __name__ == "__main__":
    cli()
