"""How every ``eamp bench`` prints its figures: one JSON object, or a rich table."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any


def print_figures(title: str, figures: Mapping[str, Any], json_out: bool) -> None:
    """``--json``: one JSON object on stdout (machines); otherwise a two-column table."""
    if json_out:
        print(json.dumps(dict(figures)), flush=True)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value", justify="right")
    for k, v in figures.items():
        table.add_row(k, str(v))
    Console().print(table)
