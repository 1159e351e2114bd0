"""The backend contract: load once at start-up, then answer (image, clip, ego) -> strategy.

Torch backends are synchronous; :class:`ThreadedBackend` runs them on a private one-worker
thread so the event loop (HTTP and Zenoh) keeps handling messages during an inference.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from shared.messages import EgoState, ObjectList, Strategy

if TYPE_CHECKING:
    from services.strategy.config import StrategySettings
    from services.strategy.images import DecodedImage


class BackendError(RuntimeError):
    """The backend was asked but gave no valid answer (timeout, HTTP error, bad output).

    These are the failures a fallback may cover.
    """


class BackendNotLoadedError(RuntimeError):
    """The backend cannot answer at all (no checkpoint, bad model path): 503, no fallback."""


@dataclass(frozen=True)
class StrategyInput:
    """What every backend sees.

    ``image`` is the newest front frame (the students' input); ``clip`` is the optional
    3-frame clip (newest first) that the teacher sees instead of the single image;
    ``objects`` is the tracked-object list of the same tick (the student's state input;
    None when the caller has none, and the student then sees empty object slots).
    """

    image: DecodedImage
    ego: EgoState
    clip: tuple[DecodedImage, ...] = ()
    description: str = ""
    objects: ObjectList | None = None


@dataclass(frozen=True)
class BackendAnswer:
    strategy: Strategy
    confidence: float
    rationale: str = ""
    model: str = ""
    probabilities: dict[str, float] | None = None


@dataclass
class BackendContext:
    """What the service hands a backend: its settings and shared clients."""

    settings: StrategySettings
    http: Any = None  # httpx.AsyncClient, opened by the service's lifespan
    extra: dict[str, Any] = field(default_factory=dict)


class Backend(ABC):
    """One strategy policy. Subclasses set ``name`` and ``kind`` and register themselves."""

    name: ClassVar[str]
    kind: ClassVar[Literal["student", "teacher"]]
    description: ClassVar[str] = ""

    def __init__(self, ctx: BackendContext) -> None:
        self.ctx = ctx
        self.loaded = False
        self.load_error: str | None = None
        self.model_name = ""

    @abstractmethod
    async def load(self) -> None:
        """Load weights / build clients; raise BackendNotLoadedError with a clear reason."""

    @abstractmethod
    async def decide(self, inp: StrategyInput) -> BackendAnswer:
        """One strategy for ``inp``; raise BackendError when no valid answer comes."""

    async def close(self) -> None:
        """Release resources (threads, sessions)."""
        return None

    def status(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "loaded": self.loaded,
            "model": self.model_name,
            "error": self.load_error,
        }


class ThreadedBackend(Backend):
    """A synchronous backend run on its own single worker thread (one inference at a time)."""

    def __init__(self, ctx: BackendContext) -> None:
        super().__init__(ctx)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"be-{self.name}")

    @abstractmethod
    def load_sync(self) -> None: ...

    @abstractmethod
    def decide_sync(self, inp: StrategyInput) -> BackendAnswer: ...

    async def load(self) -> None:
        await asyncio.get_running_loop().run_in_executor(self._pool, self.load_sync)

    async def decide(self, inp: StrategyInput) -> BackendAnswer:
        return await asyncio.get_running_loop().run_in_executor(self._pool, self.decide_sync, inp)

    async def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
