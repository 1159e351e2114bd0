"""What produced a result or a dataset: the code's version and the numeric platform,
recorded beside it."""

from __future__ import annotations

import os
import platform
import subprocess
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path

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
    out["cpu"] = _vector_unit(env)
    for name in _LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "none"
    out.update({k: env[k] for k in KERNEL_VARS if env.get(k)})
    return out


# what torch's CPU dispatch needs for each kernel level (aten/src/ATen/native/DispatchStub)
_X86_LEVELS = (
    ("AVX512", {"avx512f", "avx512bw", "avx512vl", "avx512dq"}),
    ("AVX2", {"avx2", "fma"}),
)


def _vector_unit(environ: Mapping[str, str]) -> str:
    """The kernel level torch dispatches to here (``AVX512``, ``AVX2``, ``SVE``,
    ``DEFAULT``), read from the CPU's flags rather than by importing torch (1.5 s and 250 MB
    in a process that does no maths); ``ATEN_CPU_CAPABILITY`` lowers it as it does torch's."""
    forced = environ.get("ATEN_CPU_CAPABILITY", "").strip().upper()
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return forced or "unknown"
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags = set(value.split())
            break
    if "asimd" in flags or "sve" in flags:  # aarch64
        level = "SVE" if "sve" in flags else "DEFAULT"
    else:
        level = next((name for name, need in _X86_LEVELS if need <= flags), "DEFAULT")
    return forced or level


def platform_label(p: object) -> str:
    """One line for a platform record (``unknown`` for a result that predates them)."""
    if not isinstance(p, Mapping) or not p:  # (a value garbled by hand is no platform)
        return "unknown"
    head = f"{p.get('machine', '?')}/{p.get('cpu', '?')}"
    libs = " ".join(f"{k} {p[k]}" for k in (*_LIBRARIES, "python") if k in p)
    extra = " ".join(f"{k}={p[k]}" for k in KERNEL_VARS if k in p)
    return " ".join(x for x in (head, libs, extra) if x)
