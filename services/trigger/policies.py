"""Coordination policies: when the stack asks for semantic reasoning.

``none`` (RDA: geometric MPC only), ``periodic`` (PCS: every N s), ``confidence`` (OCP:
any tracked object below confidence C), ``pcset`` (EAMP: gate + temporal filter). Each is
a class in :data:`POLICIES`; an unknown name lists the known ones. Policies only see
clips and sim time, never a clock or the bus. A policy of your own registers with
:func:`register_policy` from a module named in ``EAMP_PLUGINS`` (docs/trigger.md).
"""

from __future__ import annotations

import inspect
import re
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from services.trigger.clip import Clip
from services.trigger.filter import TemporalFilter
from shared.messages import NAME_PATTERN

if TYPE_CHECKING:
    from services.trigger.backends.base import GateBackend
    from services.trigger.settings import TriggerSettings


@dataclass(frozen=True)
class Decision:
    raw: bool
    filtered: bool
    description: str = ""
    #: why the gate's answer was unusable and counted as raw 0 (GateResult.error); "" if usable
    gate_error: str = ""


class Policy(ABC):
    name: ClassVar[str]
    needs_frames: ClassVar[bool] = False
    backend_name: str = ""

    @abstractmethod
    async def evaluate(self, clip: Clip) -> Decision: ...

    def reset(self) -> None:  # noqa: B027 (optional hook)
        """Forget everything from the previous episode."""

    async def aclose(self) -> None:  # noqa: B027 (optional hook)
        """Release the gate's clients and models."""


class NonePolicy(Policy):
    """RDA: never triggers; evaluations are still published (all zero) for the record."""

    name = "none"

    async def evaluate(self, clip: Clip) -> Decision:
        return Decision(False, False)


class PeriodicPolicy(Policy):
    """PCS: a trigger pulse at sim time 0, N, 2N, ... (first evaluation at or after each)."""

    name = "periodic"

    def __init__(self, period_s: float = 5.0) -> None:
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self._next_s = 0.0

    async def evaluate(self, clip: Clip) -> Decision:
        if clip.sim_time_s + 1e-9 >= self._next_s:
            while self._next_s <= clip.sim_time_s + 1e-9:
                self._next_s += self.period_s
            return Decision(True, True, f"periodic query (every {self.period_s:g} s)")
        return Decision(False, False)

    def reset(self) -> None:
        self._next_s = 0.0


class ConfidencePolicy(Policy):
    """OCP: triggers while any tracked object's confidence is below C; no gate."""

    name = "confidence"

    def __init__(self, threshold: float = 0.8) -> None:
        self.threshold = threshold

    async def evaluate(self, clip: Clip) -> Decision:
        objs = clip.newest_objects
        low = [o for o in (objs.objects if objs else []) if o.confidence < self.threshold]
        if not low:
            return Decision(False, False)
        o = min(low, key=lambda o: o.confidence)
        desc = f"low-confidence {o.cls.value} id={o.id} (confidence {o.confidence:.2f})"
        return Decision(True, True, desc)


class PCSETPolicy(Policy):
    """EAMP: the gate's raw bit through the m-of-K temporal filter (eq. 6-8)."""

    name = "pcset"
    needs_frames = True

    def __init__(self, gate: GateBackend, k: int = 3, m: int = 2) -> None:
        self.gate = gate
        self.backend_name = gate.name
        self.filter = TemporalFilter(k, m)
        self._last_desc = ""

    async def evaluate(self, clip: Clip) -> Decision:
        res = await self.gate.evaluate(clip)
        filtered = self.filter.update(res.bit)
        if res.bit:
            self._last_desc = res.description
        desc = res.description if res.bit else (self._last_desc if filtered else "")
        if not filtered:
            self._last_desc = ""
        return Decision(res.bit, filtered, desc, "" if res.ok else res.error or "error")

    def reset(self) -> None:
        self.filter.reset()
        self._last_desc = ""

    async def aclose(self) -> None:
        await self.gate.aclose()


def _pcset(s: TriggerSettings) -> Policy:
    from services.trigger.backends import build_backend

    return PCSETPolicy(build_backend(s.backend, s), s.k, s.m)


PolicyFactory = Callable[["TriggerSettings"], Policy]

POLICIES: dict[str, PolicyFactory] = {
    "none": lambda s: NonePolicy(),
    "periodic": lambda s: PeriodicPolicy(s.period_s),
    "confidence": lambda s: ConfidencePolicy(s.confidence_threshold),
    "pcset": _pcset,
}
BUILTIN_POLICIES = frozenset(POLICIES)
POLICY_NAME = re.compile(NAME_PATTERN)  # what a TriggerEvent's ``policy`` accepts


class UnknownPolicyError(ValueError):
    pass


def _same_code(a: PolicyFactory, b: PolicyFactory) -> bool:
    """Whether two factories are one definition (the same module imported again, such as
    a retry after it failed half-way in a notebook or test session)."""

    def where(f: PolicyFactory) -> tuple[object, ...]:
        code = getattr(f, "__code__", None)  # (two lambdas of one module: their lines differ)
        line = code.co_firstlineno if code is not None else None
        return (getattr(f, "__module__", None), getattr(f, "__qualname__", None), line)

    return where(a) == where(b) and where(a)[0] is not None


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Make ``name`` a policy (``EAMP_TRIGGER_POLICY=name``); ``factory(settings)`` builds it,
    and the policy it builds must carry that ``name`` (the events say which policy sent
    them). A built-in name, or a name another factory has, is refused: two plug-ins that
    pick one name would otherwise replace each other silently. The same factory again
    (also from the same module imported again) replaces it."""
    if not isinstance(name, str) or not POLICY_NAME.match(name):
        raise ValueError(
            f"policy name {name!r}: 1-32 characters, lowercase letters, digits, '-' or '_', "
            "starting with a letter (it travels in every TriggerEvent)"
        )
    if name in BUILTIN_POLICIES:
        raise ValueError(f"policy name {name!r} is built in; choose another name")
    if not callable(factory):
        raise TypeError(f"policy {name!r}: the factory must be callable (settings -> Policy)")
    old = POLICIES.get(name)
    if old is not None and old is not factory and not _same_code(old, factory):
        raise ValueError(f"policy {name!r} is already registered by another factory")
    POLICIES[name] = factory


def known_policies() -> list[str]:
    """Every policy name the trigger accepts now (built in, then registered)."""
    return [*sorted(BUILTIN_POLICIES), *sorted(set(POLICIES) - BUILTIN_POLICIES)]


class BadPolicyError(ValueError):
    """A registered factory failed or built something that is no usable policy."""


def build_policy(settings: TriggerSettings) -> Policy:
    name = settings.policy
    factory = POLICIES.get(name)
    if factory is None:
        raise UnknownPolicyError(
            f"unknown policy {name!r} (EAMP_TRIGGER_POLICY or --policy); known: "
            f"{', '.join(known_policies())}; a policy of your own registers with "
            "register_policy() from a module named in EAMP_PLUGINS"
        )
    if name in BUILTIN_POLICIES:  # their errors (a missing checkpoint ...) say it themselves
        return factory(settings)
    try:
        policy = factory(settings)
    except Exception as exc:
        raise BadPolicyError(
            f"policy {name!r}: its factory(settings) raised {type(exc).__name__}: {exc}"
        ) from exc
    got = getattr(policy, "name", None)
    if not isinstance(policy, Policy) or got != name:
        what = f"a {type(policy).__name__} named {got!r}" if got else repr(policy)
        raise BadPolicyError(
            f"policy {name!r}: its factory built {what}, not a Policy named {name!r} (set "
            "the class's name to the registered one)"
        )
    if not inspect.iscoroutinefunction(policy.evaluate):
        raise BadPolicyError(
            f"policy {name!r}: evaluate must be 'async def' (the trigger awaits it; run "
            "blocking work in it with asyncio.to_thread)"
        )
    return policy
