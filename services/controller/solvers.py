"""The SMPC's solver registry: :data:`SOLVERS` by name (``fatrop``, the default
``fatrop_jit``, ``ipopt``, ``ipopt_jit``), :func:`register_solver` to add one, and
:func:`make_solver` to build one for an NLP (:mod:`services.controller.ocp`). A ``*_jit``
solver is compiled through :mod:`services.controller.jit` and falls back to the interpreted
one without a C compiler.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from services.controller.jit import compiled_nlpsol

if TYPE_CHECKING:
    from services.controller.ocp import Nlp

SolverFactory = Callable[["Nlp", int], Any]
SOLVERS: dict[str, SolverFactory] = {}


def register_solver(name: str) -> Callable[[SolverFactory], SolverFactory]:
    def deco(fn: SolverFactory) -> SolverFactory:
        SOLVERS[name] = fn
        return fn

    return deco


def _fatrop(nlp: Nlp, max_iter: int, jit: bool) -> Any:
    import casadi as ca

    opts: dict[str, Any] = {
        "expand": True,
        "structure_detection": "auto",
        "equality": nlp.equality,
        "print_time": False,
        "fatrop": {"print_level": 0, "max_iter": max_iter, "tol": 1e-4, "mu_init": 1e-1},
    }
    if jit:
        compiled = compiled_nlpsol("smpc_fatrop_jit", "fatrop", nlp, opts)
        if compiled is not None:
            return compiled
    return ca.nlpsol("smpc_fatrop", "fatrop", nlp.problem, opts)


def _ipopt(nlp: Nlp, max_iter: int, jit: bool) -> Any:
    import casadi as ca

    opts: dict[str, Any] = {
        "expand": True,
        "print_time": False,
        "ipopt": {
            "print_level": 0,
            "sb": "yes",
            "max_iter": max_iter,
            "tol": 1e-4,
            "acceptable_tol": 1e-3,
            "warm_start_init_point": "yes",
            "mu_init": 1e-2,
        },
    }
    if jit:
        compiled = compiled_nlpsol("smpc_ipopt_jit", "ipopt", nlp, opts)
        if compiled is not None:
            return compiled
    return ca.nlpsol("smpc_ipopt", "ipopt", nlp.problem, opts)


@register_solver("fatrop")
def fatrop_solver(nlp: Nlp, max_iter: int) -> Any:
    """FATROP with stage-wise structure detection (Riccati-based interior point)."""
    return _fatrop(nlp, max_iter, jit=False)


@register_solver("fatrop_jit")
def fatrop_jit_solver(nlp: Nlp, max_iter: int) -> Any:
    """FATROP with the NLP functions jit-compiled by gcc."""
    return _fatrop(nlp, max_iter, jit=True)


@register_solver("ipopt")
def ipopt_solver(nlp: Nlp, max_iter: int) -> Any:
    """IPOPT (MUMPS) on the expanded SX problem."""
    return _ipopt(nlp, max_iter, jit=False)


@register_solver("ipopt_jit")
def ipopt_jit_solver(nlp: Nlp, max_iter: int) -> Any:
    """IPOPT with the NLP functions jit-compiled by gcc."""
    return _ipopt(nlp, max_iter, jit=True)


class UnknownSolverError(ValueError):
    pass


def make_solver(nlp: Nlp, name: str, max_iter: int = 50) -> Any:
    """Build the named solver for ``nlp``; an unknown name lists the known ones."""
    try:
        factory = SOLVERS[name]
    except KeyError:
        raise UnknownSolverError(
            f"unknown MPC solver {name!r}; known solvers: {', '.join(sorted(SOLVERS))}"
        ) from None
    return factory(nlp, max_iter)
