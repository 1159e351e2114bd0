"""Compiling the SMPC's NLP functions with CasADi's jit, cached on disk (the ``*_jit`` solvers).

CasADi generates the C source of the NLP's functions and calls ``jit_cc.py`` (beside this
file, standalone) as its compiler, which keeps each object file under :func:`jit_cache_dir`
keyed by the source, the flags and the compiler: a problem is compiled once per machine.
Each process builds in a scratch directory of its own, removed at exit. Without a C compiler,
or when the build fails, :func:`compiled_nlpsol` returns None and the caller falls back to
the interpreted solver. Nothing heavy at import: casadi is imported when a solver is built.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import shlex
import shutil
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.controller.ocp import Nlp

log = logging.getLogger("eamp.controller.ocp")  # (its name from before the split: logs keep it)

JIT_CACHE_ENV = "EAMP_CONTROLLER_JIT_CACHE_DIR"
JIT_FLAGS = ["-O1"]  # -O2 compiles ~3x longer for a few per cent


def jit_cache_dir() -> Path:
    """Where compiled NLP functions are kept (``$EAMP_CONTROLLER_JIT_CACHE_DIR`` or XDG)."""
    env = os.environ.get(JIT_CACHE_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "eamp" / "jit"


def _jit_opts() -> dict[str, Any]:
    """CasADi jit through :mod:`jit_cc`, which caches object files keyed by the source hash."""
    cache = jit_cache_dir()
    work = _build_dir(cache / "build")
    wrapper = Path(__file__).with_name("jit_cc.py")
    cc = os.environ.get("CC", "gcc")
    compiler = " ".join(
        shlex.quote(a) for a in (sys.executable, str(wrapper), "--cache", str(cache), "--cc", cc)
    )
    return {
        "jit": True,
        "compiler": "shell",
        "jit_name": "smpc_jit",
        "jit_temp_suffix": True,  # per-process file names; the cache key is the content
        "jit_cleanup": False,  # the whole scratch directory goes at exit (see _build_dir)
        "jit_options": {
            "compiler": compiler,
            "flags": JIT_FLAGS,
            "directory": f"{work}{os.sep}",
            "cleanup": False,
            "verbose": False,
        },
    }


def _build_dir(root: Path) -> Path:
    """This process's scratch directory for CasADi's jit files (removed at exit).

    CasADi deletes its temporary objects only when the solver is destroyed, which a process
    exiting with the solver alive never does; so each process gets ``<pid>-<random>`` under
    ``root``, removed at exit, and directories of processes that are gone are swept here.
    """
    root.mkdir(parents=True, exist_ok=True)
    for d in root.iterdir():
        pid = d.name.split("-", 1)[0]
        if d.is_dir() and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)
    work = Path(tempfile.mkdtemp(prefix=f"{os.getpid()}-", dir=root))
    atexit.register(shutil.rmtree, work, ignore_errors=True)
    return work


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _have_compiler() -> bool:
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def compiled_nlpsol(name: str, plugin: str, nlp: Nlp, opts: dict[str, Any]) -> Any:
    """The jit-compiled solver, or None (no C compiler, or the build failed) for a fallback.

    CasADi writes the generated C source into the *working directory* whatever its
    ``directory`` option says, so the build runs inside this process's scratch directory: a
    service whose cwd is not writable (a container running as ``nobody``) still compiles.
    The solver is built once at start-up, before any thread that cares about the cwd.
    """
    import casadi as ca

    if not _have_compiler():
        log.warning("no C compiler found: using the interpreted solver")
        return None
    try:
        jit = _jit_opts()
        with contextlib.chdir(jit["jit_options"]["directory"]):
            return ca.nlpsol(name, plugin, nlp.problem, {**opts, **jit})
    except Exception as exc:  # compile/link errors surface as RuntimeError
        log.warning("jit compilation failed, using the interpreted solver: %s", str(exc)[:300])
        return None
