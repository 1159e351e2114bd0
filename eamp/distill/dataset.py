"""Reading a built dataset: manifest records -> student samples, VLM samples, strategy inputs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eamp.distill.build import CARD_JSON, MANIFEST, read_jsonl
from shared.messages import EgoState, ObjectList, Strategy

if TYPE_CHECKING:
    from PIL import Image


class DatasetError(ValueError):
    """A dataset directory that is missing, empty or malformed; the message names the file."""


def load_records(root: str | Path, split: str | None = None) -> list[dict[str, Any]]:
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        raise DatasetError(
            f"{path}: no manifest (build one with `eamp dataset build --out {root}`)"
        )
    recs = read_jsonl(path)
    for n, r in enumerate(recs, 1):
        for key in ("id", "split", "label", "front_image", "ego"):
            if key not in r:
                raise DatasetError(f"{path}: record {n} lacks field {key!r}")
    if split is not None:
        recs = [r for r in recs if r["split"] == split]
    return recs


# wall-time fields of a record: two builds of the same data differ only in these
VOLATILE_FIELDS = ("seconds", "teacher_latency_ms")


def content_digest(root: str | Path) -> str:
    """sha256 (16 hex) of the manifest's records without their wall times: the same for
    every build of the same data, which the manifest file's own digest is not."""
    h = hashlib.sha256()
    for r in read_jsonl(Path(root) / MANIFEST):
        kept = {k: v for k, v in r.items() if k not in VOLATILE_FIELDS}
        h.update(json.dumps(kept, sort_keys=True).encode() + b"\n")
    return h.hexdigest()[:16]


def load_card(root: str | Path) -> dict[str, Any]:
    p = Path(root) / CARD_JSON
    return json.loads(p.read_text(encoding="utf-8")) if p.is_file() else {}


def train_val_split(
    records: list[dict[str, Any]], val_every: int = 10
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Validation = every ``val_every``-th train record in seed order (disjoint seeds)."""
    recs = sorted(records, key=lambda r: r["seed"])
    val = [r for k, r in enumerate(recs) if k % val_every == val_every - 1]
    ids = {r["id"] for r in val}
    return [r for r in recs if r["id"] not in ids], val


LABEL_RULES = ("verified", "near-best")


def relabel(
    root: str | Path, records: list[dict[str, Any]], rule: str, margin_m: float = 3.0
) -> list[dict[str, Any]]:
    """The records with their training label under ``rule``.

    ``verified``: the stored label (the held-out rule). ``near-best``: the teacher's s* only
    if feasible and within ``margin_m`` metres of the best feasible score, else the best
    feasible strategy (:func:`eamp.distill.verify.near_best_label`); needs the outcome table.
    """
    from eamp.distill.verify import RolloutResult, near_best_label

    if rule not in LABEL_RULES:
        raise DatasetError(f"unknown label rule {rule!r}; known: {', '.join(LABEL_RULES)}")
    if rule == "verified":
        return records
    out = []
    for r in records:
        if "outcomes" not in r:
            raise DatasetError(
                f"{Path(root) / MANIFEST}: sample {r['id']} has no outcome table; the near-best "
                f"label needs one (`eamp dataset outcomes --data {root}`)"
            )
        table = {k: RolloutResult(**v) for k, v in r["outcomes"].items()}
        label, source = near_best_label(r["teacher_strategy"], table, margin_m)
        if label is None:  # cannot happen for a stored sample: its label was feasible
            raise DatasetError(f"{Path(root) / MANIFEST}: sample {r['id']}: nothing feasible")
        out.append({**r, "label": label, "label_source": source})
    return out


def open_image(root: Path, rel: str) -> Image.Image:
    from PIL import Image

    p = root / rel
    try:
        with Image.open(p) as im:
            return im.convert("RGB")
    except OSError as exc:
        raise DatasetError(f"{p}: cannot read image ({exc})") from exc


def ego_of(record: dict[str, Any]) -> EgoState:
    return EgoState.model_validate(record["ego"])


def objects_of(record: dict[str, Any]) -> ObjectList | None:
    raw = record.get("objects")
    return None if raw is None else ObjectList.model_validate(raw)


def student_samples(root: str | Path, records: list[dict[str, Any]]) -> list[Any]:
    from services.strategy.student import StudentSample

    root = Path(root)
    return [
        StudentSample(
            open_image(root, r["front_image"]),
            ego_of(r),
            Strategy(r["label"]),
            objects=objects_of(r),
            description=r.get("description", ""),
        )
        for r in records
    ]


def strategy_input(root: str | Path, record: dict[str, Any]) -> Any:
    """The :class:`services.strategy.backends.StrategyInput` a backend would get for it."""
    from services.strategy.backends import StrategyInput
    from services.strategy.images import DecodedImage

    root = Path(root)
    frames = []
    for rel in record.get("clip") or [record["front_image"]]:
        data = (root / rel).read_bytes()
        frames.append(DecodedImage(open_image(root, rel), data, "image/jpeg"))
    front = frames[-1]
    return StrategyInput(
        image=front,
        ego=ego_of(record),
        clip=tuple(reversed(frames)),  # newest first, as the service passes it
        description=record.get("description", ""),
        objects=objects_of(record),
    )


def vl_samples(root: str | Path, records: list[dict[str, Any]], prompt_path: Path) -> list[Any]:
    """LoRA samples built with the hf-lora backend's own request builder (same prompt)."""
    from services.strategy.backends.hf_lora import vlm_request
    from services.strategy.prompt import StrategyPrompt
    from shared.vlm.lora import VLSample

    prompt = StrategyPrompt.load(prompt_path)
    out = []
    for r in records:
        images, text, system = vlm_request(prompt, strategy_input(root, r))
        out.append(VLSample(images=images, prompt=text, answer=r["label"], system=system))
    return out
