"""The worker pool of ``eamp bench exp2`` / ``exp3`` (:func:`run_tasks`).

Each worker process (spawned) owns one namespaced stack (trigger, strategy, controller stay up
across episodes; only the services whose settings change between methods are restarted) and
runs episodes from a shared queue, ordered by method so restarts are rare. A worker writes
each finished episode's result file itself (:func:`~eamp.experiments.results.write_result`)
and reports it to the bench process, which shows the progress.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eamp.experiments.results import FINISHED, Task, trace_path, write_result
from eamp.provenance import (
    code_version,
    controller_fingerprint,
    model_fingerprint,
    numeric_platform,
    user_settings,
)

RUN_ORDER = {"eamp": 0, "ocp": 1, "pcs": 2, "rda": 3}  # run the proposed method first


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
