"""What produced a result or a dataset: the code's version and the numeric platform,
recorded beside it."""

from __future__ import annotations

import os
import platform
import subprocess
from collections.abc import Mapping
from importlib import metadata

from shared.checkout import ROOT, in_checkout


def code_version() -> str:
    """``git describe`` of EAMP's own checkout; an installed package's version
    (``eamp-0.1.0``) when it is not one, since git would describe whatever repository the
    environment happens to sit in; ``unknown`` when neither says."""
    if in_checkout(ROOT):
        try:
            out = subprocess.run(
                ["git", "describe", "--always", "--dirty"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=10,
            )
            if described := out.stdout.strip():
                return described
        except (OSError, subprocess.SubprocessError):
            pass
    try:
        return f"eamp-{metadata.version('eamp')}"
    except metadata.PackageNotFoundError:
        return "unknown"


# variables that make torch, oneDNN, MKL, OpenBLAS or numpy pick other kernels
KERNEL_VARS = (
    "ATEN_CPU_CAPABILITY",
    "ONEDNN_MAX_CPU_ISA",
    "DNNL_MAX_CPU_ISA",
    "MKL_ENABLE_INSTRUCTIONS",
    "MKL_CBWR",
    "OPENBLAS_CORETYPE",
    "NPY_DISABLE_CPU_FEATURES",
)
_LIBRARIES = ("torch", "casadi", "numpy")


def numeric_platform(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """What sets the last bits of the models' and the solver's floats besides the code: the
    CPU architecture, the vector unit torch dispatches to, the numeric libraries' versions
    and any variable that picks other kernels. A lockstep episode repeats bit for bit on one
    platform; on another, a near tie (a gate probability at its threshold) can fall the
    other way, so results record it and ``eamp bench compare`` shows it."""
    env = os.environ if environ is None else environ
    out = {"machine": platform.machine() or "unknown", "python": platform.python_version()}
    out["cpu"] = _torch_capability()
    for name in _LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "none"
    out.update({k: env[k] for k in KERNEL_VARS if env.get(k)})
    return out


def _torch_capability() -> str:
    """torch's CPU kernel level (``AVX2``, ``AVX512``, ``DEFAULT``, ...), where installed."""
    try:
        import torch
    except ImportError:
        return "unknown"
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):
        return "unknown"


def platform_label(p: Mapping[str, str] | None) -> str:
    """One line for a platform record (``unknown`` for a result that predates them)."""
    if not p:
        return "unknown"
    head = f"{p.get('machine', '?')}/{p.get('cpu', '?')}"
    libs = " ".join(f"{k} {p[k]}" for k in (*_LIBRARIES, "python") if k in p)
    extra = " ".join(f"{k}={p[k]}" for k in KERNEL_VARS if k in p)
    return " ".join(x for x in (head, libs, extra) if x)
