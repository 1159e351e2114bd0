"""Bus wiring of the controller: subscriptions into the TickBook, one solve per world tick.

The control logic lives elsewhere: the barrier is :mod:`services.controller.lockstep`,
switching is :mod:`services.controller.switching`, the MPC is :mod:`services.controller.smpc`,
the back-off is :mod:`services.controller.backoff`. What stays here is the bus side of the
loop: which upstream is gone (followed by liveliness, so a dead one is not waited for), and in
what order a tick's back-off and solve are tried. Each solve runs in a worker thread so message
handling never blocks.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

from services.controller.backoff import FALLBACK_BACK_OFF, Backoff, backoff_command
from services.controller.config import load_config
from services.controller.lockstep import COUNTED_TOPIC, TickBook
from services.controller.settings import ControllerSettings
from services.controller.smpc import SemanticMPC
from shared.bus import Bus
from shared.codec import payload_tick
from shared.messages import (
    EgoState,
    LockstepAck,
    ObjectList,
    Route,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)
from shared.runtime import log_event

log = logging.getLogger("eamp.controller")
PROBE_AFTER_S = 1.0  # lockstep: after this long waiting for an upstream, check it is alive


def _service_of(missing: str) -> str | None:
    """Which upstream service a ``TickBook.missing`` entry waits for (None: world data)."""
    kind, _, rest = missing.partition(":")
    if kind == "ack":
        return rest
    return next((svc for svc, topic in COUNTED_TOPIC.items() if topic == kind), None)


#: whose ack a participant's ack follows (the protocol's chain): the strategy acks tick k
#: after the trigger's ack of k, so it cannot ack while the trigger is gone
ACKS_AFTER: dict[str, tuple[str, ...]] = {"strategy": ("trigger",)}


def not_waited_for(upstream: list[str], gone: set[str]) -> set[str]:
    """The upstreams a tick does not wait for: the gone ones and those whose ack follows a
    gone one's (:data:`ACKS_AFTER`)."""
    after = {svc for svc in upstream if any(dep in gone for dep in ACKS_AFTER.get(svc, ()))}
    return set(gone) | after


def build_mpc(settings: ControllerSettings) -> SemanticMPC:
    """Load the templates, with the settings' overrides, and build the solver (once)."""
    overrides: dict[str, object] = {}
    if settings.heading_margin_rad is not None:
        overrides["heading_margin_rad"] = settings.heading_margin_rad
    return SemanticMPC(
        load_config(settings.templates, **overrides),
        solver=settings.solver,
        rescue_solver=settings.rescue_solver,
        rescue_max_iter=settings.rescue_max_iter,
    )


async def run_controller(
    bus: Bus, stop: asyncio.Event, settings: ControllerSettings, mpc: SemanticMPC
) -> None:
    keys = bus.keys
    book = TickBook(upstream=list(settings.upstream), hold_s=settings.hold_s)
    backoff = Backoff(settings.backoff)
    changed = asyncio.Event()
    budget_ms = mpc.config.time_budget_ms

    def recorder(key: str, add: Callable[[object], None]) -> Callable[[object], None]:
        """The bus callback of one input: stored straight from the bus (no task wake-up
        per message), in arrival order, as the trigger and the strategy store theirs."""

        def record(msg: object) -> None:
            try:
                add(msg)
            except Exception:  # one bad message must not silence this input for good
                log.exception("input on %s not recorded", key)
            changed.set()

        return record

    def lost(topic: str) -> Callable[[str, bytes], None]:
        """A counted message, or a tick input, that did not decode: the book stops waiting for
        it (a lockstep wait would otherwise run out on every later tick of the episode)."""

        def on_drop(_key: str, payload: bytes) -> None:
            if topic in ("ego", "objects"):
                book.lose_input(topic, payload_tick(payload))
            else:
                book.lose(topic)
            changed.set()

        return on_drop

    feeds = [
        (keys.ego, EgoState, "queue", book.add_ego, lost("ego")),
        (keys.objects, ObjectList, "queue", book.add_objects, lost("objects")),
        (keys.route, Route, "latest", book.add_route, None),
        (keys.trigger, TriggerEvent, "queue", book.add_trigger, lost("trigger")),
        (keys.decision, StrategyDecision, "queue", book.add_decision, lost("decision")),
        (keys.lockstep("*"), LockstepAck, "queue", book.add_ack, None),
    ]
    for key, model, policy, add, on_drop in feeds:
        bus.subscribe(key, model, policy, callback=recorder(key, add), on_drop=on_drop)
    ticks = bus.subscribe(keys.tick, WorldTick, "queue")
    log_event(
        log,
        "controller ready",
        solver=mpc.solver_name,
        rescue=mpc.rescue.solver_name if mpc.rescue else None,
        upstream=book.upstream,
        hold_s=book.hold_s,
    )

    gone: set[str] = set()  # upstream services whose liveliness token has vanished
    told: set[str] = set()  # services whose ignored ack was logged this episode
    told_after: set[str] = set()  # not waited for after a gone upstream (logged once)
    backoff_failed = False  # its traceback was logged this episode
    # followed, not polled: a poll under load can time out and call a live service gone,
    # after which the episode would race it (and the same seed give other metrics)
    watch = bus.watch_alive()

    async def wait_ready(tick: WorldTick) -> None:
        # a dead upstream (its process killed) is not waited for: the controller goes on
        # with its last strategy; it is waited for again as soon as it acks a tick
        t0 = time.monotonic()
        deadline = t0 + settings.lockstep_wait_s
        probed = t0
        while not stop.is_set():
            # back: it acked this tick, or its token is there again (its ack comes after the
            # tick, so it is waited for again, and so is whoever acks after it)
            for svc in [s for s in gone if (s, tick.tick) in book.acks or s in watch.alive]:
                gone.discard(svc)
                told_after.clear()
                log_event(log, "upstream back", service=svc, tick=tick.tick)
            skipped = not_waited_for(book.upstream, gone)
            for svc in sorted(skipped - gone - told_after):
                told_after.add(svc)
                log_event(log, "not waiting for it: it acks after a gone upstream", service=svc)
            missing = [m for m in book.waits_for(tick) if _service_of(m) not in skipped]
            if not missing:
                return
            # an ack of the last episode's tick k is normal until this one's comes: said only
            # when it is still all there is after a while, once per episode (a wrong stamp is
            # wrong on every tick)
            ignored = book.ignored_acks(tick) if time.monotonic() - t0 >= PROBE_AFTER_S else {}
            for svc, why in ignored.items():
                if svc not in told:
                    told.add(svc)
                    log.warning(
                        "ack ignored: not this tick's; waiting for one that is",
                        extra={"fields": {"service": svc, "tick": tick.tick, "why": why}},
                    )
            now = time.monotonic()
            waiting_on = {s for m in missing if (s := _service_of(m)) is not None}
            if waiting_on and now - probed >= PROBE_AFTER_S:
                probed = now
                for svc in sorted(waiting_on - watch.alive):
                    gone.add(svc)
                    log_event(log, "upstream gone; not waiting for it", service=svc, tick=tick.tick)
                continue
            changed.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                log_event(
                    log,
                    "lockstep wait timed out; using newest inputs",
                    tick=tick.tick,
                    missing=missing,
                )
                return
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(changed.wait(), min(remaining, 0.5))

    last_strategy: object = None
    last_gaps: list[str] = []
    while not stop.is_set():
        try:
            tick = await ticks.get(timeout_s=0.5)
        except TimeoutError:
            continue
        if tick.mode == "realtime":
            while ticks.pending():  # use the newest tick, skip a backlog
                tick = await ticks.get()  # returns at once (wait_for(..., 0) would raise)
        if book.begin_tick(tick):
            mpc.reset()
            backoff.reset()
            backoff_failed = False
            gone.clear()  # the world saw every service alive before this episode's tick 0
            told.clear()
            told_after.clear()
            last_gaps = []
            log_event(log, "episode start", episode_id=tick.episode_id, tick=tick.tick)
            if abs(tick.dt_s - mpc.config.tick_dt_s) > 1e-9:  # a world of one's own, say
                log.warning(
                    "the world ticks every %g s, but the SMPC plans its first step for %g s: "
                    "set tick_dt_s in the controller's templates (EAMP_CONTROLLER_TEMPLATES)",
                    tick.dt_s,
                    mpc.config.tick_dt_s,
                )
        gaps: list[str] = []
        if tick.mode == "lockstep":
            await wait_ready(tick)
            mpc.time_budget_ms = budget_ms if settings.budget_in_lockstep else None
            gaps = book.gaps(tick)
            if gaps != last_gaps:  # logged when they change: a gone service is every tick
                log_event(
                    log, "lockstep gaps", episode_id=tick.episode_id, tick=tick.tick, gaps=gaps
                )
                last_gaps = gaps
        else:
            mpc.time_budget_ms = budget_ms
        ego, objects, route = book.inputs(tick)
        if ego is None or objects is None or route is None:
            log_event(
                log,
                "no inputs for tick; skipped",
                tick=tick.tick,
                has_ego=ego is not None,
                has_route=route is not None,
            )
            continue
        act = book.activation(tick.sim_time_s)
        was_backing = backoff.active
        cmd = None
        try:
            geom = mpc.geometry(route)
            reverse = backoff.update(
                ego,
                objects,
                act.strategy,
                geom,
                keep_out_m=mpc.config.template(act.strategy).theta.d_min_m,
                heading_margin_rad=mpc.config.heading_margin_rad,
            )
            if reverse is not None:
                if not was_backing:
                    mpc.reset()  # its warm start is a plan from where the robot was stuck
                    log_event(
                        log, "back off", tick=tick.tick, n=backoff.count, strategy=act.strategy
                    )
                steer = backoff.steer(ego, geom, reverse, mpc.config.limits.steer_max_rad)
                cmd = backoff_command(ego, reverse, act.strategy, steer)
        except Exception:  # the SMPC step below meets the same input and stops safely
            if not backoff_failed:  # once per episode, not at 20 Hz
                log.exception("back-off failed on tick %d; the SMPC steps instead", tick.tick)
            backoff_failed = True
            cmd = None
        if cmd is None:  # (make_step never raises: a failure is its fallback command)
            cmd = await asyncio.to_thread(mpc.make_step, ego, objects, route, act.strategy)
        cmd = cmd.model_copy(
            update={"tick": tick.tick, "episode_id": tick.episode_id, "lockstep_gaps": gaps}
        )
        bus.publish(keys.command, cmd)
        book.mark_solved()
        if act.strategy != last_strategy:
            log_event(
                log,
                "strategy",
                tick=tick.tick,
                sim_time_s=tick.sim_time_s,
                strategy=act.strategy,
                sigma=act.sigma,
            )
            last_strategy = act.strategy
        if cmd.fallback not in (None, FALLBACK_BACK_OFF):  # (a back-off is logged once, above)
            log_event(
                log, "fallback", tick=tick.tick, fallback=cmd.fallback, status=cmd.solver_status
            )
