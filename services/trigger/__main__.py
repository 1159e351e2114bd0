"""``python -m services.trigger``: the trigger service (PC-SET and the RDA/PCS/OCP baselines)."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from shared.cli import CHECK_HELP, CommandLine

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

cli = CommandLine(add_completion=False)


@cli.command()
def main(
    policy: str = typer.Option(None, help="none | periodic | confidence | pcset | registered"),
    backend: str = typer.Option(None, help="pcset gate backend: compact | hf-vlm | openai"),
    rate_hz: float = typer.Option(None, help="max evaluations per sim second (default 3)"),
    k: int = typer.Option(None, "--k", help="temporal filter window K"),
    m: int = typer.Option(None, "--m", help="temporal filter threshold m"),
    kinds: str = typer.Option(None, help="comma-separated event kinds that count (compact)"),
    latency: str = typer.Option(None, help="latency profile: measured | paper | <ms>"),
    prompt_file: Path = typer.Option(None, help="PC-SET prompt file (hf-vlm, openai)"),
    checkpoint: Path = typer.Option(None, help="compact gate checkpoint"),
    hf_model_path: Path = typer.Option(None, help="local Qwen3-VL directory (hf-vlm)"),
    openai_base_url: str = typer.Option(None, help="OpenAI-compatible base URL (openai)"),
    openai_model: str = typer.Option(None, help="model name on that server (openai)"),
    log_level: str = typer.Option(None, help="log level"),
    check: bool = typer.Option(
        False,
        "--check",
        help=CHECK_HELP,
    ),
) -> None:
    """Trigger service. Every option also reads EAMP_TRIGGER_<NAME> (e.g. EAMP_TRIGGER_K);
    the API key only from EAMP_TRIGGER_OPENAI_API_KEY."""
    from shared.plugins import load_plugins_or_exit

    load_plugins_or_exit()  # EAMP_PLUGINS: out-of-tree backends register before lookup
    from services.trigger.node import run_trigger
    from services.trigger.settings import TriggerSettings
    from shared.runtime import run_service, setup_logging
    from shared.settings import print_checked, settings_or_exit
    from shared.vlm.errors import VLMError

    overrides = dict(
        policy=policy,
        backend=backend,
        rate_hz=rate_hz,
        k=k,
        m=m,
        kinds=kinds,
        latency=latency,
        prompt_file=prompt_file,
        checkpoint=checkpoint,
        hf_model_path=hf_model_path,
        openai_base_url=openai_base_url,
        openai_model=openai_model,
        log_level=log_level,
    )
    settings = settings_or_exit(TriggerSettings, strict=check, **overrides)
    from services.trigger.policies import build_policy

    # models load before the bus session opens, so the liveliness token the world waits
    # for only appears once the trigger can actually evaluate
    setup_logging(settings.log_level)
    try:
        policy = build_policy(settings)
    except (ValueError, VLMError) as exc:  # unknown name, missing checkpoint or model
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if check:  # the policy and its models loaded
        print_checked("trigger", settings)
        return

    async def service(bus, stop):
        await run_trigger(bus, stop, settings, policy)

    raise typer.Exit(run_service("trigger", settings.zenoh, service, settings.log_level))


if __name__ == "__main__":
    cli()
