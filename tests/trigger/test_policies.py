"""Each coordination policy on a scripted object stream, through the engine (PC-SET's gate is
the real OpenAI client, its answers scripted by the stand-in server)."""

from __future__ import annotations

import numpy as np
import pytest

import services.trigger.policies as policies
from services.trigger.backends import build_backend
from services.trigger.clip import Clip, decode_frame
from services.trigger.engine import TriggerEngine
from services.trigger.latency import LatencyProfile
from services.trigger.policies import (
    POLICIES,
    BadPolicyError,
    ConfidencePolicy,
    Decision,
    NonePolicy,
    PCSETPolicy,
    PeriodicPolicy,
    Policy,
    UnknownPolicyError,
    build_policy,
    register_policy,
)
from services.trigger.settings import TriggerSettings
from shared.messages import ObjectClass
from tests.support.standins import Reply
from tests.trigger.helpers import DT_S, ego, jpeg_frame, obj, objects


def stream(tick: int):
    """An unknown low-confidence obstacle is in view from tick 40 to tick 80."""
    objs = [obj(1, 0.95)]
    if 40 <= tick < 80:
        objs.append(obj(2, 0.45, x_m=15.0, cls=ObjectClass.UNKNOWN))
    return objects(tick, *objs)


async def run(policy: Policy, ticks: int = 200, latency: str = "paper"):
    eng = TriggerEngine(policy, LatencyProfile.parse(latency), rate_hz=3.0, clip_stride_ticks=3)
    eng.reset("ep")
    events = []
    for t in range(ticks):
        eng.add_frame(decode_frame(jpeg_frame(t)))
        eng.add_objects(stream(t))
        eng.add_ego(ego(t))
        events += await eng.step(t, t * DT_S)
    return eng, events


async def test_none_never_triggers_but_publishes_every_evaluation() -> None:
    eng, events = await run(NonePolicy())
    assert len(events) == len(range(0, 200, 7))
    assert not any(e.raw or e.filtered for e in events)
    assert [e.eval_id for e in events] == list(range(len(events)))
    assert eng.published == len(events)
    assert all(e.policy == "none" and e.latency_ms == 333.0 for e in events)


async def test_periodic_fires_every_period() -> None:
    _, events = await run(PeriodicPolicy(period_s=2.0), ticks=201)
    fired = [round(e.sim_time_s, 2) for e in events if e.filtered]
    # evaluations are every 0.35 s (ticks 0, 7, ..., 196); the first one at or after
    # 0, 2, 4, 6 and 8 s fires
    assert fired == [0.0, 2.1, 4.2, 6.3, 8.05]
    assert all(e.raw == e.filtered for e in events)


async def test_confidence_triggers_while_a_low_confidence_object_is_seen() -> None:
    _, events = await run(ConfidencePolicy(0.8))
    on = [e for e in events if e.filtered]
    assert on and all(40 * DT_S <= e.sim_time_s < 80 * DT_S for e in on)
    assert len(on) == len([t for t in range(0, 200, 7) if 40 <= t < 80])
    assert "unknown id=2" in on[0].description
    _, none = await run(ConfidencePolicy(0.4))  # C below every confidence: never
    assert not any(e.filtered for e in none)


async def test_pcset_filters_the_gate_bits(openai_standin) -> None:
    """The gate's raw bits are the answers of a real OpenAI client to the stand-in, one per
    evaluation; the k-of-m filter under test turns them into the filtered bits."""
    bits = "0100110111000" + "0" * 20
    openai_standin.push(*[Reply.answer("1: car cuts in" if b == "1" else "0") for b in bits])
    settings = TriggerSettings(backend="openai", openai_base_url=openai_standin.base_url)
    pol = PCSETPolicy(build_backend("openai", settings), k=3, m=2)
    try:
        _, events = await run(pol, ticks=7 * len(bits))
    finally:
        await pol.gate.aclose()
    assert "".join("1" if e.raw else "0" for e in events) == bits[: len(events)]
    filt = "".join("1" if e.filtered else "0" for e in events)
    assert filt[:13] == "0000011111100"
    assert all(e.backend == "openai" and not e.gate_error for e in events)
    held = [e for e in events if e.filtered and not e.raw]
    assert held and all(e.description == "car cuts in" for e in held)


async def test_measured_latency_is_wall_time() -> None:
    ticks = iter(range(10**6))
    eng = TriggerEngine(
        NonePolicy(), LatencyProfile.parse("measured"), clock=lambda: next(ticks) * 0.010
    )
    eng.reset()
    eng.add_objects(stream(0))
    (ev,) = await eng.step(0, 0.0)
    assert ev.latency_ms == pytest.approx(10.0)


def test_registry_lists_known_names() -> None:
    assert set(POLICIES) == {"none", "periodic", "confidence", "pcset"}
    with pytest.raises(UnknownPolicyError, match=r"known:.*confidence"):
        build_policy(TriggerSettings(policy="magic"))
    assert isinstance(build_policy(TriggerSettings(policy="periodic", period_s=3)), PeriodicPolicy)


def test_settings_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EAMP_TRIGGER_K", "5")
    monkeypatch.setenv("EAMP_TRIGGER_M", "3")
    monkeypatch.setenv("EAMP_TRIGGER_KINDS", "hard_brake,jaywalk")
    monkeypatch.setenv("EAMP_TRIGGER_LATENCY", "paper")
    s = TriggerSettings()
    assert (s.k, s.m, [k.value for k in s.kinds]) == (5, 3, ["hard_brake", "jaywalk"])
    monkeypatch.setenv("EAMP_TRIGGER_M", "6")
    with pytest.raises(ValueError, match="EAMP_TRIGGER_M"):
        TriggerSettings()
    monkeypatch.setenv("EAMP_TRIGGER_M", "1")
    monkeypatch.setenv("EAMP_TRIGGER_LATENCY", "soon")
    with pytest.raises(ValueError, match="latency"):
        TriggerSettings()


class Flaky(Policy):
    """Fires, then raises at every evaluation from the third: a policy with a bug."""

    name = "flaky"

    def __init__(self) -> None:
        self.n = 0

    async def evaluate(self, clip: Clip):
        self.n += 1
        if self.n >= 3:
            raise ZeroDivisionError("division by zero")
        return Decision(True, True, "on")


class Sloppy(Policy):
    name = "sloppy"

    def __init__(self, answer) -> None:
        self.answer = answer

    async def evaluate(self, clip: Clip):
        return self.answer


async def test_a_policy_that_raises_says_off_and_the_error_is_kept() -> None:
    eng, events = await run(Flaky(), ticks=30)
    assert [e.filtered for e in events[:2]] == [True, True]
    # the bit is not held on after the bug: each evaluation that raised is an "off" event
    assert events[2:] and not any(e.raw or e.filtered for e in events[2:])
    assert events[2].description == "policy error: ZeroDivisionError: division by zero"
    # the error of each evaluation is kept until the next tick (the node logs and flags it)
    eng.reset("ep2")
    eng.add_objects(stream(0))
    eng.add_ego(ego(0))
    assert (await eng.step(0, 0.0))[0].description.startswith("policy error")
    assert isinstance(eng.last_error, ZeroDivisionError)
    assert await eng.step(1, DT_S) == [] and eng.last_error is None  # no evaluation


@pytest.mark.parametrize(
    "answer, why",
    [
        ((True, True, ""), "returned tuple, not a Decision"),
        (Decision(2, True, ""), "raw\n  Input should be a valid boolean"),  # type: ignore[arg-type]
        (Decision(True, True, None), "description\n  Input should be a valid string"),  # type: ignore[arg-type]
    ],
)
async def test_a_policy_that_returns_no_decision_is_an_error(answer, why) -> None:
    eng, events = await run(Sloppy(answer), ticks=1)
    assert len(events) == 1 and not events[0].raw and not events[0].filtered
    assert why in str(eng.last_error) and events[0].description.startswith("policy error")


async def test_numpy_bools_are_bools() -> None:
    """A gate's ``prob > threshold`` on numpy values is a numpy bool: it counts as one."""
    eng, events = await run(Sloppy(Decision(np.True_, np.False_, "numpy")), ticks=1)
    assert eng.last_error is None and events[0].raw is True and events[0].filtered is False


def test_a_registered_policy_that_cannot_work_is_refused_when_built(monkeypatch) -> None:
    monkeypatch.setattr(policies, "POLICIES", dict(POLICIES))

    class Blocking(NonePolicy):
        name = "blocking"

        def evaluate(self, clip):  # type: ignore[override]  (not async)
            return Decision(False, False)

    def broken(settings):
        raise FileNotFoundError("weights.pt")

    register_policy("blocking", lambda s: Blocking())
    register_policy("broken", broken)
    register_policy("anonymous", lambda s: object())
    with pytest.raises(BadPolicyError, match=r"'blocking': evaluate must be 'async def'"):
        build_policy(TriggerSettings(policy="blocking"))
    with pytest.raises(BadPolicyError, match=r"'broken'.*raised FileNotFoundError: weights.pt"):
        build_policy(TriggerSettings(policy="broken"))
    with pytest.raises(BadPolicyError, match=r"'anonymous': its factory built <object"):
        build_policy(TriggerSettings(policy="anonymous"))
