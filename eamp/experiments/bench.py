"""``eamp bench exp2`` / ``exp3``: the paper's Experiments 2 and 3, parallel and resumable.

Each worker process owns one namespaced stack (trigger, strategy, controller stay up across
episodes; only the services whose settings change between methods are restarted) and runs
episodes from a shared queue, ordered by method so restarts are rare. Every finished episode
is one JSON file under ``<out>/episodes/``; a rerun skips the episodes whose file exists (with
the same latency profile and mode), so an interrupted run resumes where it stopped.

Aggregation (:func:`aggregate`): per (level, method) ``srate`` is the fraction of successful
episodes (no collision, no timeout); ``ttc`` is the mean over trials of each episode's min TTC
(an episode in which no agent ever came within the 5 s TTC horizon counts as the horizon, 5 s);
``ftime``, ``tlen`` and ``svar`` are means over the successful episodes (a collision or a
stagnation ends an episode early, which would otherwise look "fast").
"""

from __future__ import annotations

import functools
import json
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import typer

from eamp.experiments.methods import LATENCY_OPTION_HELP, check_latency_profile
from eamp.provenance import code_version, numeric_platform, platform_label
from shared.settings import recordable

LEVELS: dict[str, str] = {
    "easy": "logistics-easy",
    "medium": "logistics-medium",
    "hard": "logistics-hard",
}
EXP2_METHODS = ("rda", "ocp", "pcs", "eamp")
EXP3_SCENARIO = "highway-brake"
EXP3_METHODS = ("ocp", "eamp")
TTC_HORIZON_S = 5.0  # services.world.metrics.TTC_HORIZON_S (kept literal: no heavy import)
METHOD_ORDER = {"rda": 0, "ocp": 1, "pcs": 2, "eamp": 3}  # the tables' row order
RUN_ORDER = {"eamp": 0, "ocp": 1, "pcs": 2, "rda": 3}  # run the proposed method first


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


def plan_exp2(
    trials: int,
    first_seed: int = 0,
    methods: Sequence[str] = EXP2_METHODS,
    levels: Sequence[str] = tuple(LEVELS),
    time_limit_s: float | None = None,
) -> list[Task]:
    return [
        Task("exp2", lv, LEVELS[lv], m, first_seed + i, i == 0, time_limit_s)
        for lv in levels
        for m in methods
        for i in range(trials)
    ]


def plan_exp3(
    trials: int,
    first_seed: int = 0,
    methods: Sequence[str] = EXP3_METHODS,
    scenario: str = EXP3_SCENARIO,
    time_limit_s: float | None = None,
) -> list[Task]:
    return [
        Task("exp3", "", scenario, m, first_seed + i, i == 0, time_limit_s)
        for m in methods
        for i in range(trials)
    ]


# --- result files -------------------------------------------------------------------------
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
        for key, var, _ in _VLM_PATHS:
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
        old, new = _relevant(stored_settings), _relevant(self.settings)
        if old != new:
            keys = _changed(old, new)
            return ", ".join(f"{k}={old.get(k)!r} (now {new.get(k)!r})" for k in keys)
        return None


# settings that cannot change a result: bus addressing, logging, threads and caches; model
# and controller config paths (their contents are compared instead); what the stack sets
# itself
_NEUTRAL_SUFFIXES = ("LOG_LEVEL", "TORCH_THREADS", "THREADS", "JIT_CACHE_DIR")
_NEUTRAL_KEYS = {
    "EAMP_TRIGGER_CHECKPOINT",
    "EAMP_STRATEGY_CHECKPOINT_PATH",
    "EAMP_TRIGGER_POLICY",
    "EAMP_WORLD_SCENARIO",
    "EAMP_WORLD_SEED",
    "EAMP_WORLD_MODE",
    "EAMP_WORLD_EPISODE_ID",
    "EAMP_WORLD_WAIT_FOR",
    "EAMP_WORLD_LINGER_S",
    "EAMP_WORLD_EPISODE_TIME_LIMIT_S",
    "EAMP_WORLD_CAMERA",  # frames are the same in every mode
    "EAMP_WORLD_SERVE",  # the stack sets it; a served episode is the same episode
    "EAMP_CONTROLLER_TEMPLATES",  # its content is compared instead (controller_config)
}


def _changed(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The keys whose values differ between two mappings (one side missing counts), sorted."""
    return sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))


def _plugins(models: Mapping[str, str | None]) -> dict[str, str | None]:
    return {k: v for k, v in models.items() if k.startswith(PLUGIN_PREFIX)}


def _relevant(settings: Mapping[str, str]) -> dict[str, str]:
    return {
        k: v
        for k, v in settings.items()
        if not k.startswith("EAMP_ZENOH__")
        and not k.endswith(_NEUTRAL_SUFFIXES)
        and k not in _NEUTRAL_KEYS
    }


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


PLUGIN_PREFIX = "plugin:"


def model_fingerprint() -> dict[str, str | None]:
    """sha256 (first 16 hex) of the gate and student files the services will load, and of
    the source file of each ``EAMP_PLUGINS`` module (``plugin:NAME``), whose code is part
    of the method: a stored result of other plug-in code is not resumed."""
    import hashlib

    from eamp.experiments.methods import model_paths
    from shared.plugins import plugin_names

    out: dict[str, str | None] = {}
    for name, path in zip(("gate", "student"), model_paths(), strict=True):
        try:
            out[name] = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        except OSError:
            out[name] = None
    out.update(_vlm_fingerprint())
    for name in plugin_names():
        out[PLUGIN_PREFIX + name] = _source_digest(name)
    return out


#: (fingerprint key, environment variable, digest kind) of the local VLMs a stack may load
_VLM_PATHS = (
    ("gate_vlm", "EAMP_TRIGGER_HF_MODEL_PATH", "model"),
    ("gate_adapter", "EAMP_TRIGGER_HF_ADAPTER_PATH", "adapter"),
    ("student_vlm", "EAMP_STRATEGY_MODEL_PATH", "model"),
    ("student_adapter", "EAMP_STRATEGY_ADAPTER_PATH", "adapter"),
)


def _vlm_fingerprint() -> dict[str, str | None]:
    """Digests of the hf-vlm / hf-lora directories the environment names (only those): an
    adapter retrained into the same directory is other models, so not resumed."""
    out: dict[str, str | None] = {}
    for key, var, kind in _VLM_PATHS:
        if path := os.environ.get(var, "").strip():
            from shared.vlm.qwen import adapter_digest, model_digest  # (only then: httpx)

            try:
                digest = adapter_digest if kind == "adapter" else model_digest
                out[key] = digest(Path(path))
            except OSError:
                out[key] = None
    return out


def _source_digest(module: str) -> str | None:
    """sha256 (16 hex) of a module's source file (:func:`shared.plugins.source_file`); None
    if there is none (a module that does not import fails before any episode anyway)."""
    import hashlib

    from shared.plugins import source_file

    path = source_file(module)
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16] if path else None
    except OSError:
        return None


@functools.cache
def scenario_fingerprint(scenario: str) -> str | None:
    """Digest of a scenario's validated content (not its path or name): an edited file under
    the same path counts as another scenario. None if it does not load (its episodes fail,
    and say why). Cached: one bench run reads each file once."""
    from services.world.scenarios import ScenarioError, load_scenario, scenario_digest

    try:
        return scenario_digest(load_scenario(scenario))
    except (ScenarioError, OSError):
        return None


def controller_fingerprint(environ: Mapping[str, str] | None = None) -> str | None:
    """Digest of the configuration the controller will load (``EAMP_CONTROLLER_TEMPLATES``
    or the packaged ``templates.toml``): an edited copy under the same path counts as
    different. None if it cannot be loaded (the controller then refuses to start, and says
    why)."""
    from services.controller.config import ConfigError, loaded_digest

    env = os.environ if environ is None else environ
    try:
        return loaded_digest(env.get("EAMP_CONTROLLER_TEMPLATES") or None)
    except ConfigError:
        return None


def user_settings(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ``EAMP_*`` variables the services inherit from the bench's environment (secrets
    left out, and masked inside a value): an ablation such as ``EAMP_STRATEGY_REQUERY_S=0``
    is recorded with its results instead of living only in the name of the output directory."""
    from shared.settings import is_secret_name

    env = os.environ if environ is None else environ
    return {
        k: recordable(v)
        for k, v in sorted(env.items())
        if k.startswith("EAMP_") and not is_secret_name(k)
    }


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
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rec, indent=1) + "\n")
    tmp.replace(p)
    return p


# --- aggregation (pure) -------------------------------------------------------------------
def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def aggregate(records: Sequence[dict[str, Any]], by_level: bool = True) -> list[dict[str, Any]]:
    """Rows ``{level?, method, srate, ttc, ftime, tlen, svar, n, n_success, n_ttc, ...}``."""
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        cells.setdefault((r.get("task_group", "") if by_level else "", r["method"]), []).append(r)
    rows = []
    level_rank = {lv: i for i, lv in enumerate(LEVELS)}
    for (level, method), rs in sorted(
        cells.items(), key=lambda kv: (level_rank.get(kv[0][0], 9), METHOD_ORDER.get(kv[0][1], 9))
    ):
        ok = [r for r in rs if r["success"]]
        ttcs = [TTC_HORIZON_S if r["min_ttc"] is None else float(r["min_ttc"]) for r in rs]
        row: dict[str, Any] = {"level": level} if by_level else {}
        row.update(
            method=method,
            srate=len(ok) / len(rs),
            ttc=_mean(ttcs),
            ftime=_mean([r["ftime"] for r in ok]),
            tlen=_mean([r["tlen"] for r in ok]),
            svar=_mean([r["svar"] for r in ok]),
            n=len(rs),
            n_success=len(ok),
            n_ttc=sum(1 for r in rs if r["min_ttc"] is not None),  # episodes with a finite TTC
            collisions=sum(1 for r in rs if r["collision"]),
            timeouts=sum(1 for r in rs if r["timeout"]),
            triggers=_mean([float(r["triggers"]) for r in rs]),
            # None when a stored result predates the metric (not a count of zero)
            road_departures=None
            if any("road_departures" not in r for r in rs)
            else sum(r["road_departures"] for r in rs),
            # ticks driven by a controller fallback, by kind, over the cell (None: as above)
            fallbacks=None
            if any("fallbacks" not in r for r in rs)
            else dict(sorted(sum((Counter(r["fallbacks"]) for r in rs), Counter()).items())),
        )
        rows.append(row)
    return rows


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def markdown_table(rows: Sequence[dict[str, Any]], by_level: bool = True) -> str:
    """A Markdown table like the paper's Table III (by level) or Table IV; best in bold."""
    cols = [
        ("srate", "SRate (%) ↑", max, lambda v: f"{100 * v:.0f}"),
        ("ttc", "TTC (s) ↑", max, lambda v: f"{v:.2f}"),
        ("ftime", "FTime (s) ↓", min, lambda v: f"{v:.2f}"),
        ("tlen", "TLen (m) ↓", min, lambda v: f"{v:.2f}"),
        ("svar", "SVar (m/s) ↓", min, lambda v: f"{v:.2f}"),
    ]
    if not by_level:
        cols = [c for c in cols if c[0] != "ttc"]
    head = (["Level"] if by_level else []) + ["Method"] + [c[1] for c in cols] + ["Off-road", "n"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r.get("level", ""), []).append(r)
    for level, rs in groups.items():
        best = {}
        for key, _, pick, fmt in cols:
            vals = [fmt(r[key]) for r in rs if r[key] is not None]
            if vals:
                best[key] = fmt(pick(r[key] for r in rs if r[key] is not None))
        for i, r in enumerate(rs):
            cells = ([level.capitalize() if i == 0 else ""] if by_level else []) + [
                r["method"].upper()
            ]
            for key, _, _, fmt in cols:
                if r[key] is None:
                    cells.append("-")
                    continue
                s = fmt(r[key])
                cells.append(f"**{s}**" if len(rs) > 1 and s == best.get(key) else s)
            cells += [_fmt(r.get("road_departures")), str(r["n"])]  # a count: never bold
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --- workers --------------------------------------------------------------------------------
_EMPTY = object()


def _next_task(tasks: Any) -> Any:
    import queue

    try:
        return tasks.get(timeout=0.5)
    except queue.Empty:
        return _EMPTY


def _worker_main(
    index: int,
    cpu: int | None,
    endpoint: str,
    out: str,
    latency_profile: str,
    tasks: Any,
    results: Any,
) -> None:
    """Entry point of one worker process (spawned): run tasks until a None arrives. With a
    ``cpu``, the worker and the stack it starts stay on that CPU."""
    import asyncio
    import multiprocessing as mp
    import os

    from eamp.experiments.affinity import pin_or_run_free
    from eamp.experiments.stack import die_with_parent

    # Python handlers that do nothing, not SIG_IGN: a signal already pending when SIG_IGN
    # is set prints "Signal 15 ignored due to race condition" with a traceback
    def ignore(*_: object) -> None:
        pass

    def end(*_: object) -> None:
        os._exit(128 + signal.SIGTERM)

    def on_term(*_: object) -> None:
        # once: a Ctrl-C reaches the whole process group, and the bench's SIGTERM follows
        # it; a second KeyboardInterrupt inside the stack's shutdown is a traceback wall
        signal.signal(signal.SIGINT, ignore)
        signal.signal(signal.SIGTERM, ignore)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    # blocked by the bench while it started the workers: one that came meanwhile lands now
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    die_with_parent(signal.SIGTERM)  # the bench process crashed: stop this stack too
    parent = mp.parent_process()
    if parent is not None and parent.pid != os.getppid():
        return  # it died before the line above took effect
    cpus, why_not = pin_or_run_free(cpu)
    if why_not:
        sys.stderr.write(f"worker {index}: {why_not}\n")
    holder: dict[str, Any] = {}
    try:
        asyncio.run(
            _worker(index, endpoint, Path(out), latency_profile, tasks, results, holder, cpus)
        )
    except KeyboardInterrupt:
        pass
    finally:
        # a second Ctrl-C or the bench's SIGTERM must not cut the stack's shutdown short
        # (a KeyboardInterrupt traceback from inside it); the bench kills what hangs
        signal.signal(signal.SIGINT, ignore)
        signal.signal(signal.SIGTERM, ignore)
        stack = holder.get("stack")
        if stack is not None:
            stack.close()
        # its stack is gone: a SIGTERM now (the bench ending while this process flushes its
        # queue) just ends it, instead of a KeyboardInterrupt traceback from the flush
        signal.signal(signal.SIGTERM, end)


async def _worker(
    index: int,
    endpoint: str,
    out: Path,
    latency_profile: str,
    tasks: Any,
    results: Any,
    holder: dict[str, Any],
    cpus: list[int],
) -> None:
    import asyncio
    import uuid

    from eamp.experiments.episode import evaluation_error_message, evaluation_errors, run_episode
    from eamp.experiments.methods import get_method
    from eamp.experiments.stack import Stack, StackError
    from shared.bus import Bus
    from shared.settings import ZenohSettings

    ns = f"eamp/bench-w{index}-{uuid.uuid4().hex[:6]}"
    log_dir = out / "logs" / f"worker{index}"
    stack: Stack | None = None
    version = code_version()
    models = model_fingerprint()
    settings = user_settings()
    controller = controller_fingerprint()
    platform = numeric_platform()
    zs = ZenohSettings(mode="client", connect=[endpoint], namespace=ns)
    try:
        async with Bus(zs, service="bench") as bus:
            while True:
                got = await asyncio.to_thread(_next_task, tasks)
                if got is _EMPTY:
                    continue  # (a bounded wait, so a stop never hangs in a blocked thread)
                task: Task | None = got
                if task is None:
                    break
                method = get_method(task.method)
                try:
                    t0 = time.monotonic()
                    if stack is None:
                        stack = Stack(
                            endpoint, method, latency_profile, ns, log_dir, world_server=True
                        )
                        holder["stack"] = stack
                        stack.start()
                    else:
                        stack.set_method(method)
                    res, trace = await run_episode(
                        stack,
                        bus,
                        task.scenario,
                        task.seed,
                        time_limit_s=task.time_limit_s,
                        record=task.trace,
                    )
                    # a service that died during the episode degraded it: do not keep it
                    stack.check_alive()
                    if res.state not in FINISHED:  # stopped from outside: not an outcome
                        raise StackError(f"the episode did not finish: {res.reason}")
                    if errors := evaluation_errors(res.metrics.lockstep_gap_kinds):
                        # a policy or model that raised: not kept, so a fixed one runs it again
                        raise StackError(evaluation_error_message(errors, str(log_dir)))
                    if task.trace:
                        p = trace.write_jsonl(trace_path(out, task))
                        res = res.model_copy(update={"trace": str(p)})
                    summary = res.summary()
                    summary["wall_with_setup_s"] = round(time.monotonic() - t0, 2)
                    write_result(
                        out, task, summary, version, models, settings, controller, platform
                    )
                    results.put(("ok", index, task, summary))
                except Exception as exc:  # one bad episode must not stop the experiment
                    results.put(("error", index, task, f"{type(exc).__name__}: {exc}"))
                    if stack is not None:
                        stack.close()
                        stack = None
    finally:
        if stack is not None:
            stack.close()
        results.put(("done", index, None, {"cpus": cpus}))  # where it ran, read back


def run_tasks(
    tasks: Sequence[Task],
    out: Path,
    workers: int = 2,
    latency_profile: str = "paper",
    show_progress: bool = True,
    title: str = "episodes",
    pin: bool | None = None,
) -> dict[str, Any]:
    """Run ``tasks`` on ``workers`` parallel stacks; returns timing and error figures, and
    the CPUs each worker ran on (``pin``: see :func:`~eamp.experiments.affinity.plan_cpus`)."""
    import multiprocessing as mp
    import queue

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from eamp.experiments.affinity import available_cpus, plan_cpus
    from eamp.experiments.stack import Router

    out.mkdir(parents=True, exist_ok=True)
    # grouped by method (a worker restarts its trigger only when the method changes)
    todo = sorted(tasks, key=lambda t: (RUN_ORDER.get(t.method, 9), t.group, t.seed))
    stats: dict[str, Any] = {"ran": 0, "errors": [], "episode_wall_s": [], "ticks": []}
    if not todo:
        return stats
    workers = max(1, min(workers, len(todo)))
    plan = plan_cpus(workers, available_cpus(), pin)
    stats["pinned"] = plan is not None
    stats["worker_cpus"] = {}
    ctx = mp.get_context("spawn")
    q_tasks: Any = ctx.Queue()
    q_results: Any = ctx.Queue()
    for t in todo:
        q_tasks.put(t)
    for _ in range(workers):
        q_tasks.put(None)
    router = Router(out / "logs")
    procs = []
    console = Console(stderr=True)
    t0 = time.monotonic()
    done_workers = 0
    # a worker takes Ctrl-C and SIGTERM only once its handlers are in (before, it is still
    # importing, and a signal there is a traceback): blocked here, inherited blocked, held
    # pending in the worker until it unblocks them; here they arrive after the starts
    stop_signals = {signal.SIGINT, signal.SIGTERM}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)
    try:
        for i in range(workers):
            p = ctx.Process(
                target=_worker_main,
                args=(
                    i,
                    None if plan is None else plan[i],
                    router.endpoint,
                    str(out),
                    latency_profile,
                    q_tasks,
                    q_results,
                ),
            )
            p.start()
            procs.append(p)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        with Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[last]}"),
            console=console,
            disable=not show_progress,
        ) as bar:
            pid = bar.add_task(title, total=len(todo), last="")
            while done_workers < workers:
                try:
                    kind, idx, task, payload = q_results.get(timeout=1.0)
                except queue.Empty:
                    if all(not p.is_alive() for p in procs):
                        break
                    continue
                if kind == "done":
                    done_workers += 1
                    stats["worker_cpus"][idx] = payload["cpus"]
                    continue
                if kind == "ok":
                    stats["ran"] += 1
                    stats["episode_wall_s"].append(payload["wall_s"])
                    stats["ticks"].append(payload["ticks"])
                    last = f"{task.key}: {payload['state']} ({payload['wall_s']:.0f} s)"
                else:
                    stats["errors"].append({"task": task.key, "error": payload})
                    last = f"[red]{task.key}: {payload}[/red]"
                    console.print(f"[red]episode {task.key} failed:[/red] {payload}")
                bar.update(pid, advance=1, last=last)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # (if a start failed)
        if done_workers >= workers:
            # every worker said "done" from inside its event loop; let the loops shut down
            # (a SIGTERM there ends asyncio.run with a "loop stopped" traceback)
            for p in procs:
                p.join(10)
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM: the worker stops its stack
        for p in procs:
            p.join(15)
            if p.is_alive():
                p.kill()
                p.join()
        router.close()
    stats["wall_s"] = time.monotonic() - t0
    return stats


# --- experiments ---------------------------------------------------------------------------
def _check(methods: Sequence[str], scenarios: Sequence[str] = ()) -> None:
    """Before any stack starts: the models the methods load, and the scenarios (a name that
    is not one fails here, by name, not in every episode)."""
    from rich.console import Console

    from eamp.experiments.methods import backend_notes, check_models, get_method
    from eamp.experiments.stack import check_world_mode
    from services.world.scenarios import load_scenario

    check_world_mode("lockstep")
    err = Console(stderr=True)
    if names := os.environ.get("EAMP_PLUGINS"):  # once: every method's stack imports them
        err.print(f"plug-in modules {names} (EAMP_PLUGINS)", highlight=False, markup=False)
    for m in methods:
        method = get_method(m)
        for note in backend_notes(method, plugins=False):
            err.print(note, highlight=False, markup=False)
        check_models(method)
    for sc in scenarios:
        load_scenario(sc)


def run_experiment(
    exp: str,
    tasks: list[Task],
    out: Path,
    workers: int,
    latency_profile: str,
    show_progress: bool = True,
    run: bool = True,
    pin: bool | None = None,
) -> dict[str, Any]:
    """Run what is missing (unless ``run`` is False), aggregate everything planned that has
    a result, write table/rows/plots. ``pin``: whether each worker's stack keeps to one CPU
    (None: when there are as many workers as CPUs). A run holds ``out`` (a second command
    into the same folder is refused); a report alone does not."""
    from eamp.experiments.outdir import claimed
    from eamp.experiments.run import check_out_dir

    check_out_dir(out)
    args = (exp, tasks, out, workers, latency_profile, show_progress, run, pin)
    if not run:
        return _run_experiment(*args)
    with claimed(out):
        return _run_experiment(*args)


def _run_experiment(
    exp: str,
    tasks: list[Task],
    out: Path,
    workers: int,
    latency_profile: str,
    show_progress: bool,
    run: bool,
    pin: bool | None,
) -> dict[str, Any]:
    from eamp.experiments import plots
    from eamp.experiments.trace import load_trace

    # a stored result resumes only if it was produced with this run's models and settings;
    # the others are run again (a report alone takes every stored result, and says so)
    now = Provenance.now()
    same_as = now if run else None
    stored = {t: load_result(out, t, latency_profile) for t in tasks}
    redo = {  # stale: task key -> why
        t.key: why
        for t, rec in stored.items()
        if rec is not None and (why := now.differs(rec, t.method, t.scenario))
    }
    if redo:
        k, why = next(iter(redo.items()))
        what = "are run again" if run else "are in this report anyway (--report-only)"
        sys.stderr.write(
            f"{len(redo)} stored result(s) in {out} were produced with other models or "
            f"settings and {what} (e.g. {k}: {why}); give an ablation its own --out\n"
        )
    todo = [t for t, rec in stored.items() if rec is None or (run and t.key in redo)]
    stats: dict[str, Any] = {"ran": 0, "errors": [], "episode_wall_s": [], "ticks": []}
    if run:
        stats = run_tasks(todo, out, workers, latency_profile, show_progress, exp, pin)
    out.mkdir(parents=True, exist_ok=True)
    found = [
        (t, r) for t in tasks if (r := load_result(out, t, latency_profile, same_as)) is not None
    ]
    records = [r for _, r in found]
    gaps = {t.key: r["lockstep_gaps"] for t, r in found if r.get("lockstep_gaps")}
    gap_kinds: Counter[str] = Counter()
    for r in records:
        gap_kinds.update(r.get("lockstep_gap_kinds") or {})
    versions = dict(Counter(str(r.get("code_version") or "unknown") for r in records))
    platforms = dict(Counter(platform_label(r.get("platform")) for r in records))
    by_level = exp == "exp2"
    rows = aggregate(records, by_level=by_level)
    md = markdown_table(rows, by_level=by_level)
    scenarios = sorted({t.scenario for t in tasks})
    seeds = sorted({t.seed for t in tasks})
    caption = (  # what the table is of: a custom --scenario looks like Table IV otherwise
        f"{exp} on {', '.join(f'`{x}`' for x in scenarios)}, seeds {seeds[0]}-{seeds[-1]}, "
        f"latency profile `{latency_profile}`\n\n"
        if tasks
        else ""
    )
    (out / "table.md").write_text(caption + md)
    (out / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    figures = []
    if rows:
        bars = plots.plot_exp2 if by_level else plots.plot_exp3
        note = (  # the table's caption, in plain text
            f"{exp} on {', '.join(scenarios)}, seeds {seeds[0]}-{seeds[-1]}, "
            f"latency profile {latency_profile}"
            if tasks
            else None
        )
        figures.append(str(bars(rows, out / f"{exp}.png", records=records, note=note)))
    # the qualitative figures: first trial of each cell, methods side by side
    groups = sorted({t.group for t in tasks})
    for g in groups:
        cell = [t for t in tasks if t.group == g and t.trace]
        cell.sort(key=lambda t: METHOD_ORDER.get(t.method, 9))
        traces = [load_trace(trace_path(out, t)) for t in cell if trace_path(out, t).is_file()]
        if traces:
            name = "fig7.png" if exp == "exp3" else f"traj-{g}.png"
            figures.append(str(plots.plot_fig7(traces, out / name)))
    walls = stats["episode_wall_s"]
    ticks = stats["ticks"]
    return {
        "experiment": exp,
        "scenarios": scenarios,
        "latency_profile": latency_profile,
        "rows": rows,
        "episodes_planned": len(tasks),
        "episodes_run_now": stats["ran"],
        "episodes_resumed": len(tasks) - len(todo),
        "episodes_stale": len(redo),
        "episodes_missing": len(tasks) - len(records),
        "report_only": not run,
        "errors": stats["errors"],
        # episodes that were not exact lockstep (a wait ran out): key -> ticks with gaps
        "lockstep_gaps": gaps,
        "lockstep_gap_kinds": dict(sorted(gap_kinds.items())),  # gap name -> ticks, summed
        # code version -> episodes; resuming compares models and settings, not the code, so
        # more than one version means the table mixes code (a warning says so)
        "code_versions": versions,
        # numeric platform -> episodes: more than one means floats may differ in the last
        # bits between the table's episodes (another CPU or library build; a warning says so)
        "platforms": platforms,
        "wall_s": round(stats.get("wall_s", 0.0), 1),
        "episode_wall_mean_s": round(sum(walls) / len(walls), 2) if walls else None,
        "ms_per_tick": round(1000 * sum(walls) / sum(ticks), 2) if ticks else None,
        "pinned": stats.get("pinned", False),
        # the CPUs each worker (and its stack) could run on, read back in the worker
        "worker_cpus": [cpus for _, cpus in sorted(stats.get("worker_cpus", {}).items())],
        "table_md": str(out / "table.md"),
        "figures": figures,
        "out": str(out),
    }


def _print(report: dict[str, Any], json_out: bool) -> None:
    from rich.console import Console
    from rich.markup import escape

    from eamp.figures import json_line

    # warnings go to stderr, also with --json; a path cut in two cannot be pasted: no wrap
    err = Console(stderr=True, soft_wrap=True)
    if gaps := report["lockstep_gaps"]:
        from eamp.experiments.episode import gap_warning

        err.print(
            "[yellow]warning:[/yellow] "
            + escape(gap_warning(sum(gaps.values()), len(gaps), report.get("lockstep_gap_kinds")))
            + ": "
            + escape(", ".join(sorted(gaps)))
            + ". To run them again, delete their files in "
            + f"{escape(report['out'])}/episodes and give the same command"
        )
    if len(versions := report["code_versions"]) > 1:
        err.print(
            f"[yellow]warning:[/yellow] the results in {escape(report['out'])} come from "
            f"{len(versions)} code versions ("
            + escape(", ".join(f"{v}: {n}" for v, n in sorted(versions.items())))
            + "): a resumed run keeps results produced with the same models and settings, "
            "whatever the code was; if the code changed what an episode does, run into an "
            "empty --out"
        )
    platforms = report.get("platforms") or {}
    known = [p for p in platforms if p != "unknown"]  # (unknown: stored before them)
    if len(known) > 1:
        err.print(
            f"[yellow]warning:[/yellow] the results in {escape(report['out'])} come from "
            f"{len(known)} numeric platforms ("
            + escape("; ".join(f"{v}: {n}" for v, n in sorted(platforms.items())))
            + "): lockstep repeats bit for bit on one platform; on another CPU or library "
            "build a near tie can fall the other way"
        )
    if json_out:
        sys.stdout.write(json_line(report))
    else:
        _print_table(report)
    if report["errors"]:  # a script must not read a run whose episodes failed as a success
        err.print(
            f"[red]error:[/red] {len(report['errors'])} episode(s) failed (the first: "
            f"{escape(str(report['errors'][0].get('error', ''))[:300])})"
        )
        raise typer.Exit(1)
    if report["episodes_missing"] and not report["report_only"]:  # a worker died, say
        err.print(
            f"[red]error:[/red] {report['episodes_missing']} of {report['episodes_planned']} "
            "planned episode(s) have no result, and no error says why (was a worker "
            "killed?); the table is of the others. Give the same command to run them"
        )
        raise typer.Exit(1)


def _print_table(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    rows = report["rows"]
    t = Table(title=f"{report['experiment']} ({report['latency_profile']} latency profile)")
    keys = [
        k
        for k in ("level", "method", "srate", "ttc", "ftime", "tlen", "svar", "n")
        if rows and k in rows[0]
    ]
    for k in keys:
        t.add_column(k, justify="left" if k in ("level", "method") else "right")
    for r in rows:
        t.add_row(*[_fmt(r[k], 3) for k in keys])
    c = Console()
    c.print(t)
    c.print(
        f"{report['episodes_run_now']} episodes run now, {report['episodes_resumed']} resumed, "
        f"{report['episodes_stale']} stale, {report['episodes_missing']} missing, "
        f"{len(report['errors'])} errors; {report['wall_s']} s wall"
        + (  # none ran now (all resumed): no per-episode figures
            f", {report['episode_wall_mean_s']} s per episode, {report['ms_per_tick']} ms per tick"
            if report["episode_wall_mean_s"] is not None
            else ""
        )
    )
    if report["pinned"]:  # what each worker read back, so a failed pin shows
        cpus = report["worker_cpus"]
        where = ", ".join(f"worker {i}: CPU {','.join(map(str, c))}" for i, c in enumerate(cpus))
        c.print(f"pinned ({where})")
    c.print(f"table: {report['table_md']}")
    for f in report["figures"]:
        c.print(f"figure: {f}")


def _guard(fn):
    """Clear errors for missing models / bad options; Ctrl-C stops every process cleanly."""
    from rich.console import Console
    from rich.markup import escape

    from eamp.experiments.methods import MissingModelError, UnknownMethodError
    from shared.plugins import PluginError

    err = Console(stderr=True, soft_wrap=True)  # never cut a path in an error message
    try:
        return fn()
    except (MissingModelError, UnknownMethodError, PluginError, ValueError) as exc:
        err.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        err.print("[yellow]interrupted; finished episodes are kept (rerun to resume)[/yellow]")
        raise typer.Exit(130) from None


def _names(csv: str | None, default: Sequence[str], option: str) -> list[str]:
    """A comma-separated option as names, each once (a repeated method would count its
    episodes twice in the table), in the order given; ``default`` when it is not given."""
    if csv is None:
        return list(default)
    names = list(dict.fromkeys(m.strip().lower() for m in csv.split(",") if m.strip()))
    if not names:
        raise typer.BadParameter(f"no name in {csv!r}", param_hint=option)
    return names


def _check_report(exp: str, methods: Sequence[str], out: Path) -> None:
    """--report-only reads what is there: it refuses a directory without episodes or one of
    another experiment, instead of writing an empty table over it; and unknown method names."""
    from eamp.experiments.methods import get_method

    for m in methods:
        get_method(m)
    stored = sorted((out / "episodes").glob("*.json")) if out.is_dir() else []
    if not stored:
        raise ValueError(f"--report-only: {out} holds no episodes (nothing to report)")
    kinds: Counter[str] = Counter()
    for p in stored:
        try:
            kind = str(json.loads(p.read_text()).get("task_exp"))
        except (OSError, ValueError, AttributeError):
            continue
        if kind == exp:  # one is enough: the run reads them all next
            return
        kinds[kind] += 1
    if kinds:
        other = ", ".join(f"{k} ({n})" for k, n in kinds.most_common())
        raise ValueError(f"--report-only: {out} holds results of {other}, not of {exp}")


def _pin_option() -> Any:
    """The ``--pin/--no-pin`` option that both experiments take."""
    return typer.Option(
        None,
        "--pin/--no-pin",
        help="keep each worker's stack on its own CPU (default: when --workers equals the "
        "CPUs available; results are the same either way)",
        show_default=False,
    )


def bench_exp2(
    trials: int = typer.Option(20, min=1, help="trials (seeds) per level and method"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    workers: int = typer.Option(2, min=1, max=64, help="parallel stacks (each a whole stack)"),
    out: Path = typer.Option(Path("runs/exp2"), help="results directory (resumable)"),
    latency_profile: str = typer.Option("paper", help=LATENCY_OPTION_HELP),
    first_seed: int = typer.Option(0, min=0, help="seed of the first trial"),
    methods: str = typer.Option(
        None, help="comma-separated subset of rda,ocp,pcs,eamp, or methods a plug-in registers"
    ),
    levels: str = typer.Option(None, help="comma-separated subset of easy,medium,hard"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar on stderr"),
    report_only: bool = typer.Option(
        False, "--report-only", help="run nothing: tables and figures from the stored results"
    ),
    pin: bool | None = _pin_option(),
) -> None:
    """Experiment 2 (Table III): logistics easy/medium/hard x RDA, OCP, PCS, EAMP."""
    ms = _names(methods, EXP2_METHODS, "--methods")
    lv = _names(levels, tuple(LEVELS), "--levels")

    def go() -> dict[str, Any]:
        bad = sorted(set(lv) - set(LEVELS))
        if bad:
            raise ValueError(f"unknown level(s) {bad}; known: {', '.join(LEVELS)}")
        if report_only:
            _check_report("exp2", ms, out)
        else:
            _check(ms)
        tasks = plan_exp2(trials, first_seed, ms, lv)
        lp = check_latency_profile(latency_profile)  # canonical: results resume by it
        return run_experiment("exp2", tasks, out, workers, lp, progress, not report_only, pin)

    _print(_guard(go), json_out)


def bench_exp3(
    trials: int = typer.Option(20, min=1, help="trials (seeds) per method"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    workers: int = typer.Option(2, min=1, max=64, help="parallel stacks (each a whole stack)"),
    out: Path = typer.Option(Path("runs/exp3"), help="results directory (resumable)"),
    latency_profile: str = typer.Option("paper", help=LATENCY_OPTION_HELP),
    first_seed: int = typer.Option(0, min=0, help="seed of the first trial"),
    methods: str = typer.Option(
        None,
        help="comma-separated, of rda,ocp,pcs,eamp or methods a plug-in registers (default: "
        "ocp,eamp as in Table IV)",
    ),
    scenario: str = typer.Option(EXP3_SCENARIO, help="scenario name or file"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar on stderr"),
    report_only: bool = typer.Option(
        False, "--report-only", help="run nothing: tables and figures from the stored results"
    ),
    pin: bool | None = _pin_option(),
) -> None:
    """Experiment 3 (Table IV, Fig. 7): highway-brake x OCP, EAMP."""
    ms = _names(methods, EXP3_METHODS, "--methods")

    def go() -> dict[str, Any]:
        if report_only:
            _check_report("exp3", ms, out)
        else:
            _check(ms, [scenario])
        tasks = plan_exp3(trials, first_seed, ms, scenario)
        lp = check_latency_profile(latency_profile)  # canonical: results resume by it
        return run_experiment("exp3", tasks, out, workers, lp, progress, not report_only, pin)

    _print(_guard(go), json_out)


__all__ = [
    "LEVELS",
    "Task",
    "aggregate",
    "markdown_table",
    "pending",
    "plan_exp2",
    "plan_exp3",
    "run_experiment",
    "run_tasks",
]
