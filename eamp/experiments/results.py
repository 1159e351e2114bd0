"""The result files of ``eamp bench exp2`` / ``exp3``: every finished episode is one JSON file
under ``<out>/episodes/`` (its trace, for the first trial of a cell, under ``<out>/traces/``).
A rerun skips the episodes whose file exists and was run the same way (the same latency
profile, mode, scenario, seed and time limit, and by :class:`Provenance` the same models,
plug-in code, controller configuration and settings), so an interrupted run resumes where
it stopped.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from eamp.provenance import (
    PLUGIN_PREFIX,
    VLM_PATHS,
    controller_fingerprint,
    model_fingerprint,
    numeric_platform,
    relevant_settings,
    scenario_fingerprint,
    user_settings,
)
from shared.files import write_json

LEVELS: dict[str, str] = {
    "easy": "logistics-easy",
    "medium": "logistics-medium",
    "hard": "logistics-hard",
}


@dataclass(frozen=True)
class Task:
    """One episode of an experiment."""

    exp: str
    group: str  # level (exp2) or "" (exp3)
    scenario: str
    method: str
    seed: int
    trace: bool = False  # record the JSONL trace (first trial of each cell, for the figures)
    time_limit_s: float | None = None

    @property
    def key(self) -> str:
        return f"{self.group + '-' if self.group else ''}{self.method}-s{self.seed}"


def result_path(out: Path, task: Task) -> Path:
    return out / "episodes" / f"{task.key}.json"


def trace_path(out: Path, task: Task) -> Path:
    return out / "traces" / f"{task.key}.jsonl"


@dataclass(frozen=True)
class Provenance:
    """What a stored result must have been produced with to be resumed: the model files
    the method loads and the ``EAMP_*`` settings (bus addressing and log levels aside)."""

    models: dict[str, str | None]
    settings: dict[str, str]
    controller: str | None = None  # digest of the controller's configuration

    @classmethod
    def now(cls) -> Provenance:
        return cls(model_fingerprint(), user_settings(), controller_fingerprint())

    def differs(self, rec: dict[str, Any], method: str, scenario: str | None = None) -> str | None:
        """Why ``rec`` was produced otherwise, or None: other metric definitions (a result
        that stores none has the first), models, controller config or settings; with
        ``scenario`` (the task's), also another scenario content (a result that predates
        the digest is not compared on it, as none is on code)."""
        from eamp.experiments.methods import get_method
        from services.world.metrics import METRICS_VERSION
        from shared.settings import recordable

        if rec.get("metrics_version", 1) != METRICS_VERSION:  # (none stored: before 2)
            return f"metrics version {rec.get('metrics_version', 1)} (now {METRICS_VERSION})"
        if scenario is not None and "scenario_digest" in rec:
            now = scenario_fingerprint(scenario)
            if rec["scenario_digest"] != now:
                return f"scenario {scenario} {rec['scenario_digest']} (now {now})"

        m = get_method(method)
        used = [n for n, yes in (("gate", m.needs_gate), ("student", m.needs_student)) if yes]
        stored = rec.get("models") or {}
        # a local VLM the environment names; a result that predates these digests is not
        # compared on them (its settings still name the directories), as for plug-ins
        gate = m.trigger_policy == "pcset" or m.uses_gate
        for key, var, _ in VLM_PATHS:
            asks = gate if var.startswith("EAMP_TRIGGER_") else m.trigger_policy != "none"
            if asks and key in stored:
                used.append(key)
        for name in used:
            if stored.get(name) != self.models.get(name):
                return f"{name} {stored.get(name)} (now {self.models.get(name)})"
        plug_old, plug_new = _plugins(stored), _plugins(self.models)
        # an edited plug-in makes other episodes, of every method (each service imports it);
        # a result that predates the digests is not compared on them, as for scenarios
        if plug_old != plug_new and any(k.startswith(PLUGIN_PREFIX) for k in stored):
            keys = _changed(plug_old, plug_new)
            return ", ".join(f"{k} {plug_old.get(k)} (now {plug_new.get(k)})" for k in keys)
        if rec.get("controller_config") != self.controller:
            return f"controller config {rec.get('controller_config')} (now {self.controller})"
        # stored before masking, a value may hold a secret: compared (and shown) masked
        stored_settings = {k: recordable(v) for k, v in (rec.get("settings") or {}).items()}
        old, new = relevant_settings(stored_settings), relevant_settings(self.settings)
        if old != new:
            keys = _changed(old, new)
            return ", ".join(f"{k}={old.get(k)!r} (now {new.get(k)!r})" for k in keys)
        return None


def _changed(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The keys whose values differ between two mappings (one side missing counts), sorted."""
    return sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))


def _plugins(models: Mapping[str, str | None]) -> dict[str, str | None]:
    return {k: v for k, v in models.items() if k.startswith(PLUGIN_PREFIX)}


FINISHED = ("success", "collision", "timeout")  # the states an episode result can end in


def load_result(
    out: Path, task: Task, latency_profile: str, same_as: Provenance | None = None
) -> dict[str, Any] | None:
    """The stored result of ``task`` if it is complete and was run the same way (with
    ``same_as``: also with the same models and settings: resumable)."""
    p = result_path(out, task)
    try:  # a file cut short or garbled (a crash mid-write, a bad disk) is run again
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # (JSONDecodeError and UnicodeDecodeError are ValueErrors)
        return None
    ok = (
        isinstance(rec, dict)
        and rec.get("state") in FINISHED
        and rec.get("latency_profile") == latency_profile
        and rec.get("mode") == "lockstep"
        and rec.get("scenario_arg") == task.scenario
        and rec.get("method") == task.method
        and rec.get("seed") == task.seed
        and rec.get("time_limit_s") == task.time_limit_s
        and (not task.trace or trace_path(out, task).is_file())
    )
    if ok and same_as is not None and same_as.differs(rec, task.method, task.scenario):
        return None
    return rec if ok else None


def pending(tasks: Iterable[Task], out: Path, latency_profile: str) -> list[Task]:
    return [t for t in tasks if load_result(out, t, latency_profile) is None]


def write_result(
    out: Path,
    task: Task,
    summary: dict[str, Any],
    version: str = "",
    models: dict[str, str | None] | None = None,
    settings: dict[str, str] | None = None,
    controller: str | None = None,
    platform: dict[str, str] | None = None,
) -> Path:
    from services.world.metrics import METRICS_VERSION

    p = result_path(out, task)
    p.parent.mkdir(parents=True, exist_ok=True)
    rec = {**summary, **{f"task_{k}": v for k, v in asdict(task).items()}}
    rec["scenario_arg"] = task.scenario
    rec["time_limit_s"] = task.time_limit_s
    rec["code_version"] = version
    rec["models"] = models or {}
    rec["settings"] = settings or {}
    rec["controller_config"] = controller
    rec["scenario_digest"] = scenario_fingerprint(task.scenario)
    rec["metrics_version"] = METRICS_VERSION
    rec["platform"] = platform or numeric_platform()
    return write_json(p, rec, indent=1)
