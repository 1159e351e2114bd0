"""``eamp bench strategy``: the compact student through the real HTTP server, and alone.

The server is a real ``python -m services.strategy --no-bus`` process; the client is the stdlib
``http.client`` with one keep-alive connection per worker (a lean client, so the figures are
the server's). ``model_p50_ms`` is the same checkpoint on the same image in this
process (preprocess + forward, one thread), measured in the same run.
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import typer


class BenchError(RuntimeError):
    """The server could not be benchmarked (it did not become ready): the settings' fault,
    said in one line by the command line."""


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _student(checkpoint: Path | None, seed: int, workdir: Path) -> tuple[Path, str]:
    """The checkpoint to serve and where it came from."""
    from services.strategy.config import DEFAULT_CHECKPOINT

    if checkpoint is not None:
        from services.strategy.student import load_checkpoint

        load_checkpoint(checkpoint)  # a missing or broken file fails here, before any server
        return checkpoint, f"given: {checkpoint}"
    if DEFAULT_CHECKPOINT.is_file():
        return DEFAULT_CHECKPOINT, f"shipped: {DEFAULT_CHECKPOINT.name}"
    from services.strategy.student import save_checkpoint, train_student
    from services.strategy.synthetic import synthetic_samples

    _say("no shipped student checkpoint: training a small one on synthetic images ...")
    res = train_student(synthetic_samples(60, seed), epochs=5, seed=seed)
    path = save_checkpoint(workdir / "bench_student.pt", res.model, {"name": "bench-synthetic"})
    return path, "trained now on synthetic images (no shipped checkpoint yet)"


class _Client:
    """A lean keep-alive HTTP/1.1 client (stdlib), so the figures are the server's, not the
    client library's."""

    def __init__(self, port: int) -> None:
        import http.client

        self._conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)

    def post(self, body: bytes) -> bytes:
        self._conn.request(
            "POST", "/v1/strategy", body=body, headers={"Content-Type": "application/json"}
        )
        resp = self._conn.getresponse()
        data = resp.read()
        if resp.status != 200:
            raise RuntimeError(f"POST /v1/strategy answered {resp.status}: {data[:300]!r}")
        return data

    def close(self) -> None:
        self._conn.close()


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (Linux /proc), None elsewhere."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _pct(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q))


def run_bench(
    n: int,
    concurrency: int,
    n_concurrent: int,
    width: int,
    height: int,
    seed: int,
    checkpoint: Path | None,
    workdir: Path | None = None,
) -> dict:
    """Serve the student over REST on a free port and time it (see the module doc); a
    student trained for the purpose goes to ``workdir`` (default: a temporary directory,
    removed afterwards)."""
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="eamp-bench-strategy-") as tmp:
            args = (n, concurrency, n_concurrent, width, height, seed, checkpoint)
            return run_bench(*args, workdir=Path(tmp))
    import random

    import httpx

    from services.strategy.images import encode_jpeg
    from services.strategy.synthetic import synthetic_image

    ckpt, source = _student(checkpoint, seed, workdir)
    jpeg = encode_jpeg(synthetic_image(2, random.Random(seed), (width, height)))
    payload = {
        "image_b64": base64.b64encode(jpeg).decode(),
        "ego": {
            "sim_time_s": 1.0,
            "tick": 20,
            "x_m": 0.0,
            "y_m": 0.0,
            "yaw_rad": 0.0,
            "speed_mps": 4.0,
        },
        "description": "jaywalk: pedestrian crossing ahead",
        # eight tracked objects ahead: the student encodes every one of its object slots
        "objects": {
            "sim_time_s": 1.0,
            "tick": 20,
            "objects": [
                {
                    "id": i,
                    "cls": ("car", "pedestrian", "two_wheeler", "unknown")[i % 4],
                    "x_m": 4.0 + 4.0 * i,
                    "y_m": (-1.0) ** i * 1.5,
                    "yaw_rad": 0.0,
                    "vx_mps": 1.0,
                    "vy_mps": 0.0,
                    "length_m": 2.0,
                    "width_m": 1.0,
                    "confidence": 0.9,
                }
                for i in range(8)
            ],
        },
    }
    body = json.dumps(payload).encode()
    port = _free_port()
    env = dict(os.environ, EAMP_STRATEGY_TORCH_THREADS="1", EAMP_STRATEGY_CHECKPOINT_PATH=str(ckpt))
    env["EAMP_STRATEGY_REQUIRE_READY"] = "1"  # a student that cannot load ends the server
    from eamp.launch import child_env, dies_with_me, module_command

    cmd = module_command("services.strategy", "--no-bus", "--port", str(port))
    cmd += ["--log-level", "warning"]
    _say(f"starting {' '.join(cmd[1:])}")
    proc = subprocess.Popen(  # a killed bench takes its server with it
        cmd,
        env=child_env(env),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        preexec_fn=dies_with_me(),
    )
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=30) as c:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if c.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if proc.poll() is not None or time.monotonic() > deadline:
                    if proc.poll() is None:  # stop it first: its stderr ends when it does
                        proc.kill()
                    why = proc.communicate(timeout=15)[1].decode(errors="replace")[-2000:]
                    raise BenchError(f"the strategy server did not become ready: {why}")
                time.sleep(0.1)
        conn = _Client(port)
        for _ in range(30):  # warm-up
            conn.post(body)
        _say(f"{n} sequential requests ...")
        rest_ms, compute_ms = [], []
        cpu0 = _cpu_s(proc.pid)
        for _ in range(n):
            t0 = time.perf_counter()
            data = conn.post(body)
            rest_ms.append((time.perf_counter() - t0) * 1e3)
            compute_ms.append(json.loads(data)["compute_ms"])
        cpu1 = _cpu_s(proc.pid)
        conn.close()
        server_cpu_ms = (cpu1 - cpu0) * 1e3 / n if cpu0 is not None and cpu1 else None

        _say(f"{n_concurrent} requests from {concurrency} concurrent clients ...")
        per = max(1, n_concurrent // concurrency)
        conc_ms: list[float] = []
        lock = threading.Lock()

        def worker() -> None:
            local = []
            wc = _Client(port)
            for _ in range(per):
                t0 = time.perf_counter()
                wc.post(body)
                local.append((time.perf_counter() - t0) * 1e3)
            wc.close()
            with lock:
                conc_ms.extend(local)

        threads = [threading.Thread(target=worker) for _ in range(concurrency)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - t0
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()

    _say(f"{n} model-only calls (same checkpoint, same image) ...")
    import torch

    from services.strategy import student as st
    from services.strategy.images import decode_image
    from shared.messages import EgoState, ObjectList

    torch.set_num_threads(1)
    loaded = st.load_checkpoint(ckpt)
    ego = EgoState(**payload["ego"])
    objects = ObjectList.model_validate(payload["objects"])
    desc = str(payload["description"])
    image = decode_image(jpeg, "bench").image
    model_ms, decode_model_ms = [], []
    cpu_model = 0.0
    for i in range(n + 30):
        c0 = time.process_time()
        t0 = time.perf_counter()
        x, e = st.preprocess(image, ego, loaded.config, objects=objects, description=desc)
        loaded.inference.predict_proba(x[None], e[None])
        t1 = time.perf_counter()
        if i >= 30:
            cpu_model += time.process_time() - c0
        img2 = decode_image(base64.b64decode(payload["image_b64"]), "bench").image
        x, e = st.preprocess(img2, ego, loaded.config, objects=objects, description=desc)
        loaded.inference.predict_proba(x[None], e[None])
        t2 = time.perf_counter()
        if i >= 30:
            model_ms.append((t1 - t0) * 1e3)
            decode_model_ms.append((t2 - t1) * 1e3)

    rest_p50, model_p50 = _pct(rest_ms, 50), _pct(model_ms, 50)
    return {
        "backend": "compact",
        "student": source,
        "student_params": sum(p.numel() for p in loaded.model.parameters()),
        "image": f"{width}x{height} JPEG ({len(jpeg)} bytes)",
        "requests": n,
        "rest_p50_ms": round(rest_p50, 3),
        "rest_p99_ms": round(_pct(rest_ms, 99), 3),
        "server_compute_p50_ms": round(_pct(compute_ms, 50), 3),
        "model_p50_ms": round(model_p50, 3),
        "decode_and_model_p50_ms": round(_pct(decode_model_ms, 50), 3),
        "http_overhead_ms": round(rest_p50 - model_p50, 3),
        "server_cpu_ms_per_request": None if server_cpu_ms is None else round(server_cpu_ms, 3),
        "model_cpu_ms_per_call": round(cpu_model * 1e3 / n, 3),
        "concurrency": concurrency,
        "rps": round(len(conc_ms) / elapsed, 1),
        "concurrent_p50_ms": round(_pct(conc_ms, 50), 3),
        "goal_rest_p50_ms_le_15": rest_p50 <= 15.0,
        "goal_overhead_ms_le_3": (rest_p50 - model_p50) <= 3.0,
        "cpu_count": os.cpu_count(),
        "loadavg_1m": round(os.getloadavg()[0], 2),
        "note": "client, server and other jobs share this machine's cores; see loadavg_1m",
    }


def bench_strategy(
    n: int = typer.Option(300, min=1, help="Sequential requests (and model-only calls)."),
    concurrency: int = typer.Option(4, min=1, help="Concurrent clients for the rps figure."),
    n_concurrent: int = typer.Option(400, min=1, help="Requests in the concurrent phase."),
    width: int = typer.Option(320, min=16, help="Test image width (px)."),
    height: int = typer.Option(240, min=16, help="Test image height (px)."),
    seed: int = typer.Option(
        0, min=0, help="Seed of the test image and of a freshly trained student."
    ),
    checkpoint: Path = typer.Option(None, help="Student checkpoint (default: the shipped one)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """REST latency and throughput of the compact student vs the model alone."""
    res = run_bench(n, concurrency, n_concurrent, width, height, seed, checkpoint)
    from eamp.figures import print_figures

    print_figures("eamp bench strategy (compact backend, real HTTP server)", res, json_out)
