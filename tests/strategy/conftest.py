"""Strategy-service fixtures: a real tiny student, the app on real uvicorn, request bodies."""

from __future__ import annotations

import base64
import random
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.strategy.config import StrategySettings
from services.strategy.images import encode_jpeg
from services.strategy.synthetic import synthetic_image, synthetic_samples
from shared.messages import STRATEGIES


@pytest.fixture(scope="session")
def student_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real StudentNet trained for a few epochs on generated images (seeded)."""
    from services.strategy.student import StudentConfig, save_checkpoint, train_student

    cfg = StudentConfig(image_width=64, image_height=48)
    result = train_student(
        synthetic_samples(48, seed=0),
        val_samples=synthetic_samples(12, seed=1),
        config=cfg,
        epochs=6,
        seed=0,
    )
    path = tmp_path_factory.mktemp("student") / "student.pt"
    save_checkpoint(path, result.model, {"name": "test-student", "trained_on": "synthetic"})
    return path


def jpeg_b64(strategy_index: int = 0, seed: int = 0, size=(128, 96)) -> str:
    img = synthetic_image(strategy_index, random.Random(seed), size)
    return base64.b64encode(encode_jpeg(img)).decode()


def ego_json(**kw: Any) -> dict[str, Any]:
    ego = {"sim_time_s": 1.0, "tick": 20, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 3.0}
    ego.update(kw)
    return ego


def body(strategy_index: int = 0, **kw: Any) -> dict[str, Any]:
    out = {"image_b64": jpeg_b64(strategy_index), "ego": ego_json(), "description": "test"}
    out.update(kw)
    return out


@contextmanager
def running(settings: StrategySettings) -> Iterator[str]:
    """The real app on real uvicorn (a thread, a free loopback port); yields the base URL."""
    from services.strategy.main import create_app
    from services.strategy.server import bind_socket, make_server

    sock = bind_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    server = make_server(create_app(settings), "127.0.0.1", port, "warning")
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("strategy app did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


@pytest.fixture
def serve() -> Callable[..., Any]:
    """``with serve(**settings) as client:`` a real server and an httpx client aimed at it."""

    @contextmanager
    def _serve(**kw: Any) -> Iterator[httpx.Client]:
        kw.setdefault("bus", False)
        with running(StrategySettings(**kw)) as url, httpx.Client(base_url=url, timeout=30) as c:
            yield c

    return _serve


@pytest.fixture(scope="module")
def student_client(student_ckpt: Path) -> Iterator[httpx.Client]:
    """One server with the tiny student for a whole module (error-path tables)."""
    settings = StrategySettings(checkpoint_path=student_ckpt, bus=False)
    with running(settings) as url, httpx.Client(base_url=url, timeout=30) as c:
        yield c


N_STRATEGIES = len(STRATEGIES)
