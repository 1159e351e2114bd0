"""The service core: owns the loaded backends, answers one request, applies the fallback.

REST routes, the Zenoh node and the queryable all call :meth:`StrategyEngine.decide`, so the
three paths cannot drift apart. Latency reported with a decision follows the latency profile.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any

from services.strategy.backends import (
    Backend,
    BackendAnswer,
    BackendContext,
    BackendError,
    BackendNotLoadedError,
    StrategyInput,
    UnknownBackendError,
    backend_class,
    known_backends,
)
from services.strategy.config import StrategySettings
from services.strategy.metrics import StrategyMetrics
from shared.messages import Strategy

log = logging.getLogger("eamp.strategy")

FALLBACK_POLICIES = ("keep", "none")


class AnswerFailedError(RuntimeError):
    """The backend failed and the fallback policy could not answer either (HTTP 502)."""


@dataclass(frozen=True)
class Outcome:
    """One answered request."""

    answer: BackendAnswer
    backend: str  # the backend (or "keep") whose answer this is
    requested: str  # the backend that was asked first
    latency_ms: float  # by the latency profile
    compute_ms: float  # measured wall time of the whole decision
    fallback: str | None = None  # why a fallback answered


def check_names(settings: StrategySettings) -> None:
    """Fail fast on unknown backend / fallback names, listing the known ones."""
    for name in settings.backends_to_load():
        backend_class(name)
    if settings.fallback not in FALLBACK_POLICIES:
        backend_class(settings.fallback)
    if settings.fallback == settings.backend:
        raise ValueError(f"fallback {settings.fallback!r} is the selected backend itself")


class StrategyEngine:
    def __init__(
        self, settings: StrategySettings, metrics: StrategyMetrics | None = None, http: Any = None
    ) -> None:
        check_names(settings)
        self.settings = settings
        self.metrics = metrics or StrategyMetrics()
        self.backends: dict[str, Backend] = {}
        self.current: Strategy | None = None  # last strategy decided on the bus
        # per backend: answers failed in a row and the last failure (redacted by the clients):
        # a loaded teacher that cannot be reached is still "ready" (a fallback may answer), so
        # /readyz says that it is failing and /v1/backends (behind the token) what failed
        self.failing: dict[str, tuple[int, str | None]] = {}
        self._http = http
        self._own_http = False
        self._started = False
        self._loaded = asyncio.Event()

    # --- lifecycle ---------------------------------------------------------------------
    async def start(self) -> None:
        """Load every configured backend; a failure is recorded, never raised."""
        if self._started:
            return
        self._started = True
        if self._http is None:
            import httpx

            self._http = httpx.AsyncClient()
            self._own_http = True
        ctx = BackendContext(self.settings, http=self._http)
        for name in self.settings.backends_to_load():
            backend = backend_class(name)(ctx)
            self.backends[name] = backend
            t0 = time.perf_counter()
            try:
                await backend.load()
                backend.loaded = True
                log.info(
                    "backend %s loaded (%s) in %.0f ms",
                    name,
                    backend.model_name,
                    (time.perf_counter() - t0) * 1e3,
                )
            except Exception as exc:  # a load failure must leave the service up and say why
                backend.load_error = str(exc) or type(exc).__name__
                log.error("backend %s not loaded: %s", name, backend.load_error)
            self.metrics.loaded.labels(name).set(1 if backend.loaded else 0)
        self._loaded.set()

    async def wait_started(self) -> None:
        """Return once start() has tried to load every backend."""
        await self._loaded.wait()

    async def stop(self) -> None:
        for backend in self.backends.values():
            await backend.close()
        if self._own_http and self._http is not None:
            await self._http.aclose()

    @property
    def ready(self) -> bool:
        b = self.backends.get(self.settings.backend)
        return b is not None and b.loaded

    def readiness(self) -> dict[str, Any]:
        b = self.backends.get(self.settings.backend)
        reason = None
        if b is None:
            reason = "starting: backends not loaded yet"
        elif not b.loaded:
            reason = b.load_error
        backends = [
            {**x.status(), "failed_in_a_row": self.failures(x.name)[0]}
            for x in self.backends.values()
        ]
        n_selected = self.failures(self.settings.backend)[0]
        return {
            "ready": self.ready,
            "backend": self.settings.backend,
            "reason": reason,
            # loaded, but its last answer failed: the fallback policy decides meanwhile
            "degraded": self.ready and n_selected > 0,
            "backends": backends,
        }

    def failures(self, name: str) -> tuple[int, str | None]:
        """How many of ``name``'s answers failed in a row, and the last failure (None when
        its last answer did not fail). The text may name the teacher's URL or quote its
        answer: /v1/backends, which the API token guards, shows it, /readyz does not."""
        return self.failing.get(name, (0, None))

    # --- answering -----------------------------------------------------------------------
    def _usable(self, name: str) -> Backend:
        backend_class(name)  # UnknownBackendError lists the known names
        b = self.backends.get(name)
        if b is None:
            loaded = ", ".join(self.backends) or "none"
            raise BackendNotLoadedError(
                f"backend {name!r} is not loaded in this service (loaded: {loaded}); "
                "add it to EAMP_STRATEGY_PRELOAD"
            )
        if not b.loaded:
            raise BackendNotLoadedError(b.load_error or f"backend {name!r} is not loaded")
        return b

    def _profile_ms(self, backends: list[Backend], measured_ms: float) -> float:
        if self.settings.latency_profile == "measured":
            return measured_ms
        p = self.settings.paper_latency
        return sum(p.teacher_ms if b.kind == "teacher" else p.student_ms for b in backends)

    async def _ask(self, b: Backend, inp: StrategyInput) -> BackendAnswer:
        t0 = time.perf_counter()
        try:
            answer = await b.decide(inp)
        except BackendError as exc:
            self.metrics.errors.labels(b.name, "answer").inc()
            self._failed(b.name, str(exc))
            raise exc
        except Exception as exc:  # a bug in a backend must not kill the caller
            self.metrics.errors.labels(b.name, "internal").inc()
            log.exception("backend %s raised", b.name)
            why = f"backend {b.name} failed: {type(exc).__name__}: {exc}"
            self._failed(b.name, why)
            raise BackendError(why) from exc
        else:
            self.failing.pop(b.name, None)
            return answer
        finally:
            self.metrics.latency.labels(b.name).observe(time.perf_counter() - t0)

    def _failed(self, name: str, why: str) -> None:
        self.failing[name] = (self.failures(name)[0] + 1, why[:300])

    async def decide(
        self, inp: StrategyInput, backend: str | None = None, source: str = "rest"
    ) -> Outcome:
        """Ask ``backend`` (default: the selected one); on failure apply the fallback policy.

        Raises UnknownBackendError (400), BackendNotLoadedError (503) or AnswerFailedError (502).
        """
        name = (backend or self.settings.backend).strip().lower()
        t0 = time.perf_counter()
        try:
            first = self._usable(name)
        except (UnknownBackendError, BackendNotLoadedError):
            self.metrics.requests.labels(
                name if name in known_backends() else "unknown", source, "unavailable"
            ).inc()
            raise
        asked = [first]
        try:
            answer = await self._ask(first, inp)
        except BackendError as exc:
            outcome = await self._fallback(first, inp, str(exc), asked, t0, source)
        else:
            ms = (time.perf_counter() - t0) * 1e3
            outcome = Outcome(answer, name, name, self._profile_ms(asked, ms), ms)
            self.metrics.requests.labels(name, source, "ok").inc()
        if source == "bus":
            self.current = outcome.answer.strategy
        return outcome

    async def _fallback(
        self,
        first: Backend,
        inp: StrategyInput,
        why: str,
        asked: list[Backend],
        t0: float,
        source: str,
    ) -> Outcome:
        policy = self.settings.fallback
        log.warning("backend %s failed (%s); fallback policy %s", first.name, why, policy)
        if policy == "none" or policy == first.name:
            self.metrics.requests.labels(first.name, source, "error").inc()
            raise AnswerFailedError(f"{why} (fallback policy: {policy})")
        if policy == "keep":
            kept = self.current or Strategy.CRUISE
            note = "current strategy" if self.current else "nominal strategy (none decided yet)"
            answer = BackendAnswer(
                strategy=kept,
                confidence=0.0,
                rationale=f"kept the {note} because {first.name} failed",
                model="",
            )
            ms = (time.perf_counter() - t0) * 1e3
            self.metrics.fallbacks.labels(first.name, "keep").inc()
            self.metrics.requests.labels(first.name, source, "fallback").inc()
            return Outcome(
                answer,
                "keep",
                first.name,
                self._profile_ms(asked, ms),
                ms,
                fallback=f"{first.name} failed: {why}; kept {kept.value}",
            )
        try:
            second = self._usable(policy)
            asked.append(second)
            answer = await self._ask(second, inp)
        except (BackendError, BackendNotLoadedError) as exc:
            self.metrics.requests.labels(first.name, source, "error").inc()
            raise AnswerFailedError(f"{why}; fallback {policy} failed too: {exc}") from exc
        ms = (time.perf_counter() - t0) * 1e3
        self.metrics.fallbacks.labels(first.name, policy).inc()
        self.metrics.requests.labels(first.name, source, "fallback").inc()
        return Outcome(
            answer,
            policy,
            first.name,
            self._profile_ms(asked, ms),
            ms,
            fallback=f"{first.name} failed: {why}; answered by {policy}",
        )
