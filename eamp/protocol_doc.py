"""Generate the message-field tables of docs/protocol.md from the pydantic models.

``python -m eamp.protocol_doc`` rewrites the part of docs/protocol.md between the markers;
a test fails when the file and the models disagree, so the doc cannot drift.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel, BeforeValidator, Strict

from shared import messages as m

BEGIN = "<!-- BEGIN GENERATED FIELDS -->"
END = "<!-- END GENERATED FIELDS -->"
DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"


# messages.Int/Float/Bool: the plain type (every field is strict, the text says so)
_STRICT = re.compile(r"Annotated\[(\w+), [^\[\]]*?Strict\(strict=True\)\]")
_OPTIONAL = re.compile(r"Optional\[(\w+)\]")


def _type_name(annotation: Any) -> str:
    text = getattr(annotation, "__name__", None) or str(annotation)
    name = (
        (
            str(annotation).replace("typing.", "").replace("shared.messages.", "")
            if text in ("Optional", "Union", "Literal") or "[" in str(annotation)
            else text
        )
        .replace("<class '", "")
        .replace("'>", "")
    )
    return _OPTIONAL.sub(r"\1 | None", _STRICT.sub(r"\1", name))


def _constraint(c: Any) -> str:
    if isinstance(c, Strict | BeforeValidator):  # every field is strict (the text says so)
        return ""
    for attr, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
        if hasattr(c, attr):
            return f"{sym} {getattr(c, attr)}"
    for attr, word in (("min_length", "min length"), ("max_length", "max length")):
        if hasattr(c, attr):
            return f"{word} {getattr(c, attr)}"
    return str(c)


def model_table(model: type[BaseModel]) -> str:
    rows = ["| field | type | required | notes |", "|---|---|---|---|"]
    for name, f in model.model_fields.items():
        notes = f.description or ""
        cons = [text for c in f.metadata if (text := _constraint(c))]
        if cons:
            notes = (notes + " " + ", ".join(cons)).strip()
        req = (
            "yes"
            if f.is_required()
            else f"no (default `{f.get_default(call_default_factory=True)!r}`)"
        )
        rows.append(f"| `{name}` | `{_type_name(f.annotation)}` | {req} | {notes} |")
    return "\n".join(rows)


def generated() -> str:
    parts = [BEGIN, ""]
    for model in (*m.MESSAGE_TYPES, m.TrackedObject, m.RoutePoint, m.EpisodeMetrics):
        schema = getattr(model, "SCHEMA", "record")
        parts += [f"### {model.__name__} (`{schema}`)", "", (model.__doc__ or "").strip(), ""]
        parts += [model_table(model), ""]
    parts += [
        "Enumerations: "
        + "; ".join(
            f"`{e.__name__}` = {', '.join(v.value for v in e)}"
            for e in (m.Strategy, m.ObjectClass, m.EventKind)
        ),
        "",
        END,
    ]
    return "\n".join(p for p in parts)


def render(text: str) -> str:
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    return head + generated() + tail


if __name__ == "__main__":
    if not DOC.is_file():  # an installed package has no docs/: this is a checkout's tool
        sys.exit(f"error: {DOC} not found: run this in a checkout of EAMP (it rewrites its docs)")
    new = render(DOC.read_text())
    if "--check" in sys.argv:
        sys.exit(0 if new == DOC.read_text() else 1)
    DOC.write_text(new)
