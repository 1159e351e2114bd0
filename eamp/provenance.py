"""What produced a result or a dataset, recorded beside it: the code's version, the numeric
platform, and the digests of what an episode loads (the gate and student files, local VLMs,
plug-in sources, the scenario's content, the controller's configuration) with the ``EAMP_*``
settings that can change a result (:func:`relevant_settings`). The bench resumes a stored
result only when these match, and ``eamp bench compare`` shows them. Cheap to import (the
CLI imports it at start): whatever reads a model, a scenario or the controller's
configuration is imported inside the function that needs it.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path

from shared.checkout import ROOT, in_checkout
from shared.files import file_digest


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


PLUGIN_PREFIX = "plugin:"


def model_fingerprint() -> dict[str, str | None]:
    """sha256 (first 16 hex) of the gate and student files the services will load, and of
    the source file of each ``EAMP_PLUGINS`` module (``plugin:NAME``), whose code is part
    of the method: a stored result of other plug-in code is not resumed."""
    from eamp.experiments.methods import model_paths
    from shared.plugins import plugin_names

    out: dict[str, str | None] = {}
    for name, path in zip(("gate", "student"), model_paths(), strict=True):
        try:
            out[name] = file_digest(path)
        except OSError:
            out[name] = None
    out.update(_vlm_fingerprint())
    for name in plugin_names():
        out[PLUGIN_PREFIX + name] = _source_digest(name)
    return out


#: (fingerprint key, environment variable, digest kind) of the local VLMs a stack may load
VLM_PATHS = (
    ("gate_vlm", "EAMP_TRIGGER_HF_MODEL_PATH", "model"),
    ("gate_adapter", "EAMP_TRIGGER_HF_ADAPTER_PATH", "adapter"),
    ("student_vlm", "EAMP_STRATEGY_MODEL_PATH", "model"),
    ("student_adapter", "EAMP_STRATEGY_ADAPTER_PATH", "adapter"),
)


def _vlm_fingerprint() -> dict[str, str | None]:
    """Digests of the hf-vlm / hf-lora directories the environment names (only those): an
    adapter retrained into the same directory is other models, so not resumed."""
    out: dict[str, str | None] = {}
    for key, var, kind in VLM_PATHS:
        if path := os.environ.get(var, "").strip():
            from shared.vlm.qwen import adapter_digest, model_digest  # (only then: httpx)

            try:
                digest = adapter_digest if kind == "adapter" else model_digest
                out[key] = digest(Path(path))
            except OSError:
                out[key] = None
    return out


def _source_digest(module: str) -> str | None:
    """sha256 (16 hex) of a module's source file (:func:`shared.plugins.source_file`); None
    if there is none (a module that does not import fails before any episode anyway)."""
    from shared.plugins import source_file

    path = source_file(module)
    try:
        return file_digest(path) if path else None
    except OSError:
        return None


@functools.cache
def scenario_fingerprint(scenario: str) -> str | None:
    """Digest of a scenario's validated content (not its path or name): an edited file under
    the same path counts as another scenario. None if it does not load (its episodes fail,
    and say why). Cached: one bench run reads each file once."""
    from services.world.scenarios import ScenarioError, load_scenario, scenario_digest

    try:
        return scenario_digest(load_scenario(scenario))
    except (ScenarioError, OSError):
        return None


def controller_fingerprint(environ: Mapping[str, str] | None = None) -> str | None:
    """Digest of the configuration the controller will load (``EAMP_CONTROLLER_TEMPLATES``
    or the packaged ``templates.toml``): an edited copy under the same path counts as
    different. None if it cannot be loaded (the controller then refuses to start, and says
    why)."""
    from services.controller.config import ConfigError, loaded_digest

    env = os.environ if environ is None else environ
    try:
        return loaded_digest(env.get("EAMP_CONTROLLER_TEMPLATES") or None)
    except ConfigError:
        return None


def user_settings(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ``EAMP_*`` variables the services inherit from the bench's environment (secrets
    left out, and masked inside a value): an ablation such as ``EAMP_STRATEGY_REQUERY_S=0``
    is recorded with its results instead of living only in the name of the output directory."""
    from shared.settings import is_secret_name, recordable

    env = os.environ if environ is None else environ
    return {
        k: recordable(v)
        for k, v in sorted(env.items())
        if k.startswith("EAMP_") and not is_secret_name(k)
    }


# settings that cannot change a result: bus addressing, logging, threads and caches; model
# and controller config paths (their contents are compared instead); what the stack sets
# itself
_NEUTRAL_SUFFIXES = ("LOG_LEVEL", "TORCH_THREADS", "THREADS", "JIT_CACHE_DIR")
_NEUTRAL_KEYS = {
    "EAMP_TRIGGER_CHECKPOINT",
    "EAMP_STRATEGY_CHECKPOINT_PATH",
    "EAMP_TRIGGER_POLICY",
    "EAMP_WORLD_SCENARIO",
    "EAMP_WORLD_SEED",
    "EAMP_WORLD_MODE",
    "EAMP_WORLD_EPISODE_ID",
    "EAMP_WORLD_WAIT_FOR",
    "EAMP_WORLD_LINGER_S",
    "EAMP_WORLD_EPISODE_TIME_LIMIT_S",
    "EAMP_WORLD_CAMERA",  # frames are the same in every mode
    "EAMP_WORLD_SERVE",  # the stack sets it; a served episode is the same episode
    "EAMP_CONTROLLER_TEMPLATES",  # its content is compared instead (controller_config)
}


def relevant_settings(settings: Mapping[str, str]) -> dict[str, str]:
    """The ``settings`` that can change a result (bus addressing and the neutral ones above
    left out): what the bench's resume check and ``eamp bench compare`` look at."""
    return {
        k: v
        for k, v in settings.items()
        if not k.startswith("EAMP_ZENOH__")
        and not k.endswith(_NEUTRAL_SUFFIXES)
        and k not in _NEUTRAL_KEYS
    }
