"""How every ``eamp bench`` prints its figures: one JSON object, or a rich table."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinity as None: ``json.dumps`` would write ``NaN``,
    which is not JSON (most parsers other than Python's refuse it)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def json_line(value: Any) -> str:
    """The one JSON object a ``--json`` command prints (NaN and infinities as null)."""
    return json.dumps(json_safe(value), allow_nan=False) + "\n"


def print_figures(title: str, figures: Mapping[str, Any], json_out: bool) -> None:
    """``--json``: one JSON object on stdout (machines); otherwise a two-column table."""
    if json_out:
        print(json_line(dict(figures)), end="", flush=True)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value", justify="right")
    for k, v in figures.items():
        table.add_row(k, str(v))
    Console().print(table)
