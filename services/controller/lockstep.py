"""Bookkeeping of the controller's inputs per tick: the LOCKSTEP barrier, pure (no I/O).

For tick k the controller needs the ego state and objects of tick k, a route, and for each
configured upstream participant its ``LockstepAck`` of tick k with every message it counted
(``published``) received. Messages of a previous episode are told apart by episode id and sim
time, because ordering across keys is not guaranteed. A counted message that arrived but
did not decode (:meth:`TickBook.lose`) is not waited for: it will never come, and the gaps
say it was lost. (A tick's own ego state, objects or ack that did not decode is waited for
as before, one bounded wait: stray bytes beside the real message would otherwise let the
tick go on without it.)
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass, field

from services.controller.switching import Activation, SustainedActivation
from shared.messages import (
    EgoState,
    LockstepAck,
    ObjectList,
    Route,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)

KEEP = 256  # per-tick entries kept (a few seconds at 20 Hz)
COUNTED_TOPIC = {"trigger": "trigger", "strategy": "decision"}  # service -> counted input


def _put(store: OrderedDict, key: object, value: object) -> None:
    store[key] = value
    store.move_to_end(key)
    while len(store) > KEEP:
        store.popitem(last=False)


@dataclass
class TickBook:
    """What has been received, and whether tick k may be solved."""

    upstream: list[str] = field(default_factory=lambda: ["trigger", "strategy"])
    hold_s: float = 3.0

    def __post_init__(self) -> None:
        self.switching = SustainedActivation(self.hold_s)
        self.egos: OrderedDict[int, EgoState] = OrderedDict()
        self.objects: OrderedDict[int, ObjectList] = OrderedDict()
        self.acks: OrderedDict[tuple[str, int], LockstepAck] = OrderedDict()
        self.route: Route | None = None
        self.latest_ego: EgoState | None = None
        self.latest_objects: ObjectList | None = None
        self.episode_id: str | None = None
        self.last_tick: WorldTick | None = None
        # every counted input of the current episode, in arrival order
        self.triggers: list[TriggerEvent] = []
        self.decisions: list[StrategyDecision] = []
        # what had been received when the last tick was solved (see mark_solved)
        self._routes = 0
        self._mark: tuple[int, int, int] | None = None
        # arrival order of the per-tick inputs: a new episode drops the last one's, whose
        # tick numbers (and sim times) its own reuse
        self._arrivals = 0
        self._arrived: dict[str, OrderedDict[int, int]] = {
            "ego": OrderedDict(),
            "objects": OrderedDict(),
        }
        self._solved_at = 0
        self._taken: tuple[int, int, int, int] = (0, 0, 0, 0)  # as inputs() last saw them
        # counted messages that arrived but did not decode, this episode (and as many as when
        # the last tick was solved: a new episode's own come after)
        self.lost: Counter[str] = Counter()
        self._lost_solved: Counter[str] = Counter()
        # the ticks whose ego state or objects came but did not decode (see lose_input)
        self.undecoded: dict[str, set[int]] = {"ego": set(), "objects": set()}

    # --- inputs --------------------------------------------------------------------------
    def add_ego(self, msg: EgoState) -> None:
        self.undecoded["ego"].discard(msg.tick)
        _put(self.egos, msg.tick, msg)
        self._arrive("ego", msg.tick)
        self.latest_ego = msg

    def add_objects(self, msg: ObjectList) -> None:
        self.undecoded["objects"].discard(msg.tick)
        _put(self.objects, msg.tick, msg)
        self._arrive("objects", msg.tick)
        self.latest_objects = msg

    def _arrive(self, kind: str, tick: int) -> None:
        self._arrivals += 1
        _put(self._arrived[kind], tick, self._arrivals)  # kept and let go as the store is

    def add_route(self, msg: Route) -> None:
        self.route = msg
        self._routes += 1

    def mark_solved(self) -> None:
        """Tick solved: every input received before its inputs were taken belongs to a solved
        tick, so whatever arrived since (even during the solve: the next episode's first
        messages can) belongs to the next episode."""
        nt, nd, nr, self._solved_at = self._taken
        self._mark = (nt, nd, nr)
        self._lost_solved = Counter(self.lost)
        if self.last_tick is not None:  # (what is solved can no longer go without anything)
            for ticks in self.undecoded.values():
                ticks.difference_update([k for k in ticks if k <= self.last_tick.tick])

    def add_ack(self, msg: LockstepAck) -> None:
        _put(self.acks, (msg.service, msg.tick), msg)

    def add_trigger(self, msg: TriggerEvent) -> None:
        self.triggers.append(msg)
        self.switching.on_trigger(msg)

    def add_decision(self, msg: StrategyDecision) -> None:
        self.decisions.append(msg)
        self.switching.on_decision(msg)

    def lose(self, topic: str) -> None:
        """A counted message (``trigger`` or ``decision``) that did not decode."""
        if topic not in COUNTED_TOPIC.values():
            raise ValueError(f"not a counted topic: {topic!r}")
        self.lost[topic] += 1

    def lose_input(self, kind: str, tick: int | None) -> None:
        """An ``ego`` or ``objects`` payload that did not decode, of ``tick`` where it could
        still be read (:func:`shared.codec.payload_tick`): that tick does not wait for it
        (:meth:`waits_for`) and says so (``objects:lost``), whether it came before the
        WorldTick or after (topics arrive on separate threads, in either order). Of no
        readable tick, it cannot be told apart from a stray payload, and the tick's input is
        waited for as usual. A valid input of the same tick clears it."""
        if kind not in self._arrived:
            raise ValueError(f"not a tick input: {kind!r}")
        if tick is not None:
            self.undecoded[kind].add(tick)

    def received(self, service: str) -> int | None:
        topic = COUNTED_TOPIC.get(service)
        if topic == "trigger":
            return len(self.triggers)
        if topic == "decision":
            return len(self.decisions)
        return None  # a participant whose output we do not consume: its ack is enough

    # --- ticks ---------------------------------------------------------------------------
    def begin_tick(self, tick: WorldTick) -> bool:
        """Register tick k; returns True when it starts a new episode (state was reset)."""
        prev = self.last_tick
        new = prev is None or tick.episode_id != self.episode_id or tick.tick < prev.tick
        self.last_tick = tick
        if not new:
            return False
        self.episode_id = tick.episode_id
        # inputs of the new episode are not past its first tick (sim time)
        horizon = tick.sim_time_s + 0.5 * tick.dt_s
        if prev is not None and self._mark is not None:
            # a long-lived controller: keep only what arrived after the previous episode's
            # last solved tick (an old event at t=0 would otherwise look like a new one), and
            # of that only what is not later than this tick (a late answer to the last
            # episode's final seconds is no input of this one)
            nt, nd, nr = self._mark
            triggers, decisions = self.triggers[nt:], self.decisions[nd:]
            if self._routes <= nr:
                self.route = None  # the previous episode's route, maybe another scenario
            for kind, store in (("ego", self.egos), ("objects", self.objects)):
                old = [
                    k
                    for k in store
                    if self._arrived[kind].get(k, 0) <= self._solved_at
                    or (tick.mode == "lockstep" and k > tick.tick)  # not published yet
                ]
                for k in old:
                    del store[k]
                    self._arrived[kind].pop(k, None)
            # the newest that is left (the stores are in arrival order), or none
            self.latest_ego = next(reversed(self.egos.values()), None)
            self.latest_objects = next(reversed(self.objects.values()), None)
        else:
            triggers, decisions = self.triggers, self.decisions
        if prev is not None:  # what is kept must already belong to the new episode
            triggers = [e for e in triggers if e.sim_time_s <= horizon]
            decisions = [d for d in decisions if d.sim_time_s <= horizon]
        if prev is not None:  # losses after the last solve are the new episode's own
            self.lost = self.lost - self._lost_solved
        self._lost_solved = Counter()
        self._mark = None
        self.switching.reset()
        self.triggers, self.decisions = [], []
        for e in triggers:
            self.add_trigger(e)
        for d in decisions:
            self.add_decision(d)
        return True

    def _same_time(self, msg_time_s: float, tick: WorldTick) -> bool:
        return abs(msg_time_s - tick.sim_time_s) <= 0.5 * tick.dt_s

    def ego_for(self, tick: WorldTick) -> EgoState | None:
        e = self.egos.get(tick.tick)
        return e if e is not None and self._same_time(e.sim_time_s, tick) else None

    def objects_for(self, tick: WorldTick) -> ObjectList | None:
        o = self.objects.get(tick.tick)
        return o if o is not None and self._same_time(o.sim_time_s, tick) else None

    def missing(self, tick: WorldTick) -> list[str]:
        """What tick k still waits for (empty: ready to solve)."""
        out = []
        if self.route is None:
            out.append("route")
        if self.ego_for(tick) is None:
            out.append("ego")
        if self.objects_for(tick) is None:
            out.append("objects")
        for svc in self.upstream:
            ack = self.acks.get((svc, tick.tick))
            if ack is None or not self._ack_matches(ack, tick):
                out.append(f"ack:{svc}")
                continue
            got = self.received(svc)
            if got is not None and got + self.lost[COUNTED_TOPIC[svc]] < ack.published:
                out.append(f"{COUNTED_TOPIC[svc]}:{got}/{ack.published}")
        return out

    def waits_for(self, tick: WorldTick) -> list[str]:
        """What of :meth:`missing` is still to come: not an input of this tick that came but
        did not decode (a gap of the tick, ``objects:lost``: a world that sent it malformed
        would otherwise have every tick wait out the lockstep timeout)."""
        return [m for m in self.missing(tick) if not self._undecoded(m, tick)]

    def _undecoded(self, what: str, tick: WorldTick) -> bool:
        return tick.tick in self.undecoded.get(what, ())

    def _lost_gaps(self, tick: WorldTick) -> list[str]:
        """The counted messages of this episode that an ack counts and only losses account
        for (``trigger:lost:1``); a loss that no ack counts (a stray payload) is no gap."""
        out = []
        for svc in self.upstream:
            ack = self.acks.get((svc, tick.tick))
            if ack is None or not self._ack_matches(ack, tick):
                continue
            got, topic = self.received(svc), COUNTED_TOPIC.get(svc)
            if got is not None and topic is not None and got < ack.published and self.lost[topic]:
                out.append(f"{topic}:lost:{min(self.lost[topic], ack.published - got)}")
        return out

    def gaps(self, tick: WorldTick) -> list[str]:
        """What solving tick k now goes without: its own missing inputs, and what each
        upstream ack says its service went without (``service:what``). Empty: tick k is
        exact, as a lockstep run that repeats needs it to be."""
        lost = [f"{m}:lost" if self._undecoded(m, tick) else m for m in self.missing(tick)]
        out = lost + self._lost_gaps(tick)
        for svc in self.upstream:
            ack = self.acks.get((svc, tick.tick))
            if ack is not None and self._ack_matches(ack, tick):
                out += [f"{svc}:{g}" for g in ack.gaps]
        return out

    def _ack_matches(self, ack: LockstepAck, tick: WorldTick) -> bool:
        return self.ack_mismatch(ack, tick) is None

    def ack_mismatch(self, ack: LockstepAck, tick: WorldTick) -> str | None:
        """Why an ack numbered tick k is not tick k's (None: it is). A replacement service
        that stamps its ack with another time or episode is never taken, and this says why."""
        if ack.episode_id and tick.episode_id and ack.episode_id != tick.episode_id:
            return f"its episode_id {ack.episode_id!r} is not the tick's {tick.episode_id!r}"
        if not self._same_time(ack.sim_time_s, tick):
            return (
                f"its sim_time_s {ack.sim_time_s:g} is not the tick's {tick.sim_time_s:g} "
                f"(within {0.5 * tick.dt_s:g} s)"
            )
        return None

    def ignored_acks(self, tick: WorldTick) -> dict[str, str]:
        """The upstream acks numbered tick k that are not tick k's, with the reason."""
        out = {}
        for svc in self.upstream:
            ack = self.acks.get((svc, tick.tick))
            if ack is not None and (why := self.ack_mismatch(ack, tick)) is not None:
                out[svc] = why
        return out

    def inputs(self, tick: WorldTick) -> tuple[EgoState | None, ObjectList | None, Route | None]:
        """Tick k's inputs, or the newest ones (realtime mode, or a lockstep timeout)."""
        self._taken = (len(self.triggers), len(self.decisions), self._routes, self._arrivals)
        ego = self.ego_for(tick) or self.latest_ego
        objects = self.objects_for(tick) or self.latest_objects
        if objects is None and ego is not None:
            objects = ObjectList(sim_time_s=ego.sim_time_s, tick=ego.tick, objects=[])
        return ego, objects, self.route

    def activation(self, t_s: float) -> Activation:
        return self.switching.update(t_s)
