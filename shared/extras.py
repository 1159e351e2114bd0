"""Which pip extra provides an optional dependency: a base install (``pip install eamp``)
that runs a command needing one gets a line that says what to install, not a traceback."""

from __future__ import annotations

# top-level module -> the extras of pyproject.toml that bring it
EXTRA_OF = {
    "casadi": "controller",
    "matplotlib": "world",
    "torch": "trigger, strategy",
    "transformers": "trigger, strategy",
    "tokenizers": "trigger, strategy",
    "httpx": "trigger, strategy",
    "peft": "trigger, strategy",
    "fastapi": "strategy",
    "uvicorn": "strategy",
    "starlette": "strategy",
}


def missing_extra(exc: BaseException) -> str | None:
    """What to install for a ModuleNotFoundError of an optional dependency; None otherwise."""
    if not isinstance(exc, ModuleNotFoundError) or not exc.name:
        return None
    top = exc.name.split(".", 1)[0]
    if exc.name != top or top not in EXTRA_OF:  # a submodule missing: the package is there
        return None
    return (
        f"{top} is not installed: it comes with the extra(s) {EXTRA_OF[top]} of eamp; "
        "install them all with pip install 'eamp[all]' (in a checkout: make setup)"
    )
