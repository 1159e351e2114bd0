"""``eamp bench bus``: message latency through the project's bus vs bare zenoh-python.

Latency is half the round trip of a ping echoed by a second process (one clock, no skew).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import threading
import time
import uuid

import numpy as np
import typer

from eamp.figures import print_figures
from eamp.launch import child_env, module_command
from shared import messages as m
from shared.bus import Bus
from shared.jpeg import encode_jpeg
from shared.settings import ZenohSettings


def _percentiles(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, dtype=float) / 2e3  # half round trip, microseconds
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def test_frame(width: int = 640, height: int = 360) -> bytes:
    """A deterministic 640x360 JPEG with road-like structure (not flat, not pure noise)."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([(x * 255 // width), (y * 255 // height), ((x + y) % 64) * 4], -1)
    img = (img + rng.integers(0, 24, img.shape)).clip(0, 255).astype(np.uint8)
    return encode_jpeg(img, 80)


def _spawn(prefix: str, env: dict[str, str], raw: bool) -> subprocess.Popen[bytes]:
    cmd = module_command("eamp.bench_bus_peer", prefix, *(["--raw"] if raw else []))
    return subprocess.Popen(cmd, env=child_env(env), stdin=subprocess.PIPE)


async def _wait_token(bus: Bus, key: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = await asyncio.to_thread(
            lambda: list(bus.session.liveliness().get(key, timeout=0.5))
        )
        if any(r.ok is not None for r in replies):
            return
        await asyncio.sleep(0.1)
    raise RuntimeError(f"bench peer did not come up ({key})")


async def _project_pings(bus: Bus, prefix: str, kind: str, msg: m.Message, n: int) -> list[int]:
    model = type(msg)
    sub = bus.subscribe(f"{prefix}/pong/{kind}", model, policy="queue")
    key = f"{prefix}/ping/{kind}"
    out = []
    for i in range(n + n // 10):
        t0 = time.perf_counter_ns()
        bus.publish(key, msg)
        await sub.get(timeout_s=5.0)
        if i >= n // 10:  # warm-up discarded
            out.append(time.perf_counter_ns() - t0)
    sub.close()
    return out


def _raw_pings(session, prefix: str, payload: bytes, n: int) -> list[int]:
    got = threading.Event()
    sub = session.declare_subscriber(f"{prefix}/pong/raw", lambda s: got.set())
    pub = session.declare_publisher(f"{prefix}/ping/raw")
    time.sleep(0.3)
    out = []
    for i in range(n + n // 10):
        got.clear()
        t0 = time.perf_counter_ns()
        pub.put(payload)
        if not got.wait(5.0):
            raise RuntimeError("raw echo timed out")
        if i >= n // 10:
            out.append(time.perf_counter_ns() - t0)
    sub.undeclare()
    pub.undeclare()
    return out


async def run_bench(n: int, endpoint: str | None) -> dict[str, float | int | str]:
    from shared.router import open_router

    router = None
    if endpoint is None:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        router = open_router([endpoint])
    prefix = f"eamp/bench-{uuid.uuid4().hex[:6]}"
    settings = ZenohSettings(mode="client", connect=[endpoint], namespace=prefix)
    env = dict(
        os.environ,
        EAMP_ZENOH__MODE="client",
        EAMP_ZENOH__CONNECT=json.dumps([endpoint]),
        EAMP_ZENOH__NAMESPACE=prefix,
        EAMP_ZENOH__MULTICAST="false",
    )
    small = m.EgoState(
        sim_time_s=12.35,
        tick=247,
        x_m=53.2,
        y_m=-1.75,
        yaw_rad=0.0123,
        speed_mps=3.81,
        steer_rad=0.002,
        accel_mps2=-0.4,
    )
    frame = m.CameraFrame(
        sim_time_s=12.35, tick=247, encoding="jpeg", width=640, height=360, data=test_frame()
    )
    from shared.codec import encode

    result: dict[str, float | int | str] = {
        "n": n,
        "small_bytes": len(encode(small)),
        "frame_bytes": len(encode(frame)),
        "endpoint": endpoint,
        "method": "half round trip via a second process and a router",
    }
    peers = [_spawn(prefix, env, raw=False), _spawn(prefix, env, raw=True)]
    try:
        async with Bus(settings, service="bench") as bus:
            await _wait_token(bus, f"{prefix}/alive/bench-echo")
            await _wait_token(bus, f"{prefix}/alive/bench-raw")
            await asyncio.sleep(0.3)
            typer.echo("bench bus: small messages (project bus)", err=True)
            s = await _project_pings(bus, prefix, "small", small, n)
            result["small_p50_us"], result["small_p99_us"] = _percentiles(s)
            typer.echo("bench bus: frames (project bus)", err=True)
            f = await _project_pings(bus, prefix, "frame", frame, max(100, n // 5))
            result["frame_p50_us"], result["frame_p99_us"] = _percentiles(f)
            typer.echo("bench bus: small messages (bare zenoh)", err=True)
            r = await asyncio.to_thread(_raw_pings, bus.session, prefix, encode(small), n)
            result["raw_small_p50_us"], result["raw_small_p99_us"] = _percentiles(r)
    finally:
        for p in peers:
            if p.stdin:
                p.stdin.close()
        for p in peers:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        if router is not None:
            router.close()
    result["ratio_to_raw"] = round(
        float(result["small_p50_us"]) / float(result["raw_small_p50_us"]), 3
    )
    return result


def bench_bus(
    n: int = typer.Option(2000, min=1, help="Small-message pings (frames: n/5, at least 100)."),
    endpoint: str = typer.Option(None, help="Use this router instead of starting one."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Latency of small and frame messages between two processes, and of bare zenoh."""
    res = asyncio.run(run_bench(n, endpoint))
    for k, v in res.items():
        if isinstance(v, float):
            res[k] = round(v, 1) if k.endswith("_us") else v
    print_figures("eamp bench bus (microseconds, half round trip)", res, json_out)
