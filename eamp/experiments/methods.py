"""The compared methods as pure configuration of one stack (paper sec. V baselines).

The four methods run the *same* processes (world, trigger, strategy, controller); they differ
only in the trigger's coordination policy (RDA: none, PCS: periodic, OCP: confidence, EAMP:
PC-SET with the compact gate). Every method that can raise a trigger asks the same compact
strategy student, so the comparison isolates *when* semantic reasoning is invoked. A method
of your own is a policy a plug-in registers plus :func:`register_method` (docs/trigger.md).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from shared.messages import NAME_PATTERN

LatencyName = Literal["measured", "paper"]
LATENCY_PROFILES: tuple[str, ...] = ("measured", "paper")


class Method(BaseModel):
    """How one method configures the trigger and strategy services."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=NAME_PATTERN, description="what --method takes")
    label: str = Field(min_length=1, description="the name used in the paper's tables")
    trigger_policy: str = Field(
        pattern=NAME_PATTERN,
        description="built in (none, periodic, confidence, pcset) or registered by a plug-in",
    )
    trigger_backend: str = "compact"
    strategy_backend: str = "compact"
    description: str = ""
    uses_gate: bool = Field(
        default=False,
        description="a plug-in policy that asks the trigger's gate backend, as PC-SET does: "
        "the compact gate's file is then checked before a run, and its digest decides "
        "whether a stored bench result resumes",
    )

    @property
    def needs_gate(self) -> bool:
        """The trigger loads the compact gate model (PC-SET, or a policy that says it does)."""
        uses = self.trigger_policy == "pcset" or self.uses_gate
        return uses and self.trigger_backend == "compact"

    @property
    def needs_camera(self) -> bool:
        """Someone reads camera frames: the gate, or the student when an edge is answered.
        RDA never triggers, so its world renders nothing (same simulation, less CPU)."""
        return self.trigger_policy != "none"

    @property
    def needs_student(self) -> bool:
        """The strategy service is asked at all (RDA never triggers, so it needs no model)."""
        return self.trigger_policy != "none" and self.strategy_backend == "compact"


#: the paper's four; :func:`register_method` adds to it
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            name="rda",
            label="RDA",
            trigger_policy="none",
            description="geometric MPC only, never asks for semantic reasoning",
        ),
        Method(
            name="pcs",
            label="PCS",
            trigger_policy="periodic",
            description="queries the strategy model at fixed intervals",
        ),
        Method(
            name="ocp",
            label="OCP",
            trigger_policy="confidence",
            description="queries when a tracked object's perception confidence is low",
        ),
        Method(
            name="eamp",
            label="EAMP",
            trigger_policy="pcset",
            description="PC-SET (compact gate + m-of-K filter) triggers the compact student",
        ),
    )
}


BUILTIN_METHODS = frozenset(METHODS)


class UnknownMethodError(ValueError):
    pass


def register_method(method: Method) -> Method:
    """Make ``method`` one that ``eamp run --method`` and ``eamp bench ... --methods`` take.
    Called from a module named in ``EAMP_PLUGINS``, which every service imports too, so the
    module also registers the method's policy (``register_policy``) where the trigger runs.
    A built-in name, or a name with another definition, is refused; the same one again is a
    no-op (returns it)."""
    if method.name in BUILTIN_METHODS:
        raise ValueError(f"method name {method.name!r} is built in; choose another name")
    if METHODS.get(method.name, method) != method:
        raise ValueError(f"method {method.name!r} is already registered otherwise")
    METHODS[method.name] = method
    return method


class MissingModelError(RuntimeError):
    """A method needs a model file that is not there; the message says which and how to fix."""


#: Method field -> the service setting a user may give to swap the model behind it (a real
#: VLM gate or student, a cloud teacher); the policy is what makes the method, so it is not one.
BACKEND_SETTINGS = {
    "trigger_backend": "EAMP_TRIGGER_BACKEND",
    "strategy_backend": "EAMP_STRATEGY_BACKEND",
}


def get_method(name: str, env: Mapping[str, str] | None = None) -> Method:
    """The method ``name`` with the backends the environment chooses (``EAMP_TRIGGER_BACKEND``,
    ``EAMP_STRATEGY_BACKEND``; the compact models when unset). The plug-ins of
    ``EAMP_PLUGINS`` are imported first (their methods and policies exist then; PluginError
    when one does not import). A trigger policy in the environment that is not the method's
    is refused: the method is that policy. So is a method whose policy nobody registered,
    before any process starts."""
    from services.trigger.policies import POLICIES, known_policies
    from shared.plugins import load_plugins

    env = os.environ if env is None else env
    load_plugins(env)
    m = METHODS.get(name.strip().lower())
    if m is None:
        raise UnknownMethodError(
            f"unknown method {name!r}; known: {', '.join(METHODS)} (a method of your own is "
            "registered by a module named in EAMP_PLUGINS: docs/trigger.md)"
        )
    if m.trigger_policy not in POLICIES:
        raise UnknownMethodError(
            f"method {m.name!r} uses trigger policy {m.trigger_policy!r}, which is not "
            f"registered (known: {', '.join(known_policies())}); the module that registers the "
            "method must also call services.trigger.policies.register_policy"
        )
    policy = env.get("EAMP_TRIGGER_POLICY", "").strip().lower()
    if policy and policy != m.trigger_policy:
        which = ", ".join(f"{x.name}: {x.trigger_policy}" for x in METHODS.values())
        raise UnknownMethodError(
            f"EAMP_TRIGGER_POLICY={policy!r} is set, but method {m.name!r} is the "
            f"{m.trigger_policy!r} policy: a method is its policy ({which}); unset the "
            "variable or choose the method"
        )
    update = {f: env[k].strip() for f, k in BACKEND_SETTINGS.items() if env.get(k, "").strip()}
    return m.model_copy(update=update) if update else m


def backend_notes(
    method: Method, env: Mapping[str, str] | None = None, plugins: bool = True
) -> list[str]:
    """One line per thing the environment swapped in (a backend, the controller's templates,
    plug-in modules unless ``plugins`` is false), for the user to see before a run
    measures it."""
    environ = os.environ if env is None else env
    default = METHODS.get(method.name, method)
    notes = []
    for field, key in BACKEND_SETTINGS.items():
        got, usual = getattr(method, field), getattr(default, field)
        if got != usual:
            notes.append(
                f"{method.label}: {key}={got} from the environment (the method's own: {usual})"
            )
    if templates := environ.get("EAMP_CONTROLLER_TEMPLATES"):
        notes.append(f"{method.label}: the controller's templates from {templates}")
    if plugins and (names := environ.get("EAMP_PLUGINS")):
        notes.append(f"{method.label}: plug-in modules {names} (EAMP_PLUGINS)")
    return notes


LATENCY_MODELS: tuple[str, ...] = ("trigger", "student", "teacher")
LATENCY_OPTION_HELP = (
    "paper (the paper's fixed model latencies: deterministic in lockstep) | measured; "
    "either with fixed latencies in ms for some of trigger, student, teacher, such as "
    "paper,student=500,trigger=100"
)
_LATENCY_HELP = (
    "use measured, paper, or a base with fixed latencies in ms, such as "
    "'paper,student=500,trigger=100' (trigger, student, teacher)"
)


def parse_latency_profile(spec: str) -> tuple[LatencyName, dict[str, float]]:
    """``measured``, ``paper``, or either followed by fixed latencies (``name=ms``) for some
    models: a latency sweep (what if the student took as long as the cloud teacher?) without
    editing a profile. The strategy's fixed latencies exist only in the paper profile, so
    ``student=``/``teacher=`` need the ``paper`` base; ``trigger=`` goes with either."""
    parts = [p.strip() for p in spec.strip().lower().split(",")]
    base, fixed = parts[0], {}
    if base not in LATENCY_PROFILES:
        raise ValueError(f"unknown latency profile {spec!r}: {_LATENCY_HELP}")
    for part in parts[1:]:
        name, eq, value = part.partition("=")
        name = name.strip()
        if not eq or name not in LATENCY_MODELS:
            raise ValueError(f"latency profile {spec!r}: bad part {part!r}: {_LATENCY_HELP}")
        try:
            ms = float(value.strip().removesuffix("ms"))
        except ValueError:
            raise ValueError(
                f"latency profile {spec!r}: {name} needs a number of ms, got {value!r}"
            ) from None
        if not (ms >= 0.0 and ms != float("inf")):
            raise ValueError(f"latency profile {spec!r}: {name} must be >= 0 ms, got {value!r}")
        if name in fixed:
            raise ValueError(f"latency profile {spec!r}: {name} given twice")
        fixed[name] = ms
    if base == "measured" and {"student", "teacher"} & set(fixed):
        raise ValueError(
            f"latency profile {spec!r}: a fixed student or teacher latency needs the paper "
            "base (e.g. 'paper,student=500'); only trigger= goes with measured"
        )
    return base, fixed  # type: ignore[return-value]


def check_latency_profile(spec: str) -> str:
    """The canonical spelling of ``spec`` (the one results record and resume by)."""
    base, fixed = parse_latency_profile(spec)
    return ",".join([base, *(f"{k}={fixed[k]:g}" for k in LATENCY_MODELS if k in fixed)])


def service_env(method: Method, latency_profile: str) -> dict[str, dict[str, str]]:
    """Per service, the environment variables that make this method (on top of the user's)."""
    base, fixed = parse_latency_profile(latency_profile)
    strategy = {
        "EAMP_STRATEGY_BACKEND": method.strategy_backend,
        "EAMP_STRATEGY_LATENCY_PROFILE": base,
        "EAMP_STRATEGY_PORT": "0",  # several stacks share the machine: any free port
        # no episode without the method's model; for RDA too, which never asks it: one value
        # for every method, so a worker's stack switching methods restarts the trigger only
        "EAMP_STRATEGY_REQUIRE_READY": "true",
    }
    for model in ("student", "teacher"):
        if model in fixed:
            strategy[f"EAMP_STRATEGY_PAPER_LATENCY__{model.upper()}_MS"] = repr(fixed[model])
    return {
        "trigger": {
            "EAMP_TRIGGER_POLICY": method.trigger_policy,
            "EAMP_TRIGGER_BACKEND": method.trigger_backend,
            "EAMP_TRIGGER_LATENCY": repr(fixed["trigger"]) if "trigger" in fixed else base,
        },
        "strategy": strategy,
        "controller": {},
    }


def model_paths(env: Mapping[str, str] | None = None) -> tuple[Path, Path]:
    """(gate checkpoint, student checkpoint) as the services resolve them from ``env``."""
    from services.strategy.config import DEFAULT_CHECKPOINT as STUDENT
    from services.trigger.settings import DEFAULT_CHECKPOINT as GATE

    env = os.environ if env is None else env
    gate = env.get("EAMP_TRIGGER_CHECKPOINT") or str(GATE)
    student = env.get("EAMP_STRATEGY_CHECKPOINT_PATH") or str(STUDENT)
    return Path(gate), Path(student)


def check_models(method: Method, env: Mapping[str, str] | None = None) -> None:
    """Raise :class:`MissingModelError` when ``method`` needs a model file that is missing."""
    gate, student = model_paths(env)
    missing = []
    if method.needs_gate and not gate.is_file():
        missing.append(
            f"the compact PC-SET gate {gate} (train it with `eamp train gate`, or set "
            "EAMP_TRIGGER_CHECKPOINT)"
        )
    if method.needs_student and not student.is_file():
        missing.append(
            f"the compact strategy student {student} (shipped by the distillation step; "
            "set EAMP_STRATEGY_CHECKPOINT_PATH to use another file)"
        )
    if missing:
        raise MissingModelError(
            f"method {method.name!r} needs a model that is not shipped: " + "; ".join(missing)
        )
