"""``eamp dataset build``: keyframes -> teacher s* -> physical verification -> D_pv on disk.

Layout under ``--out`` (default ``data/distill``)::

    manifest.jsonl        one verified sample per line (train and heldout), see docs
    rejections.jsonl      every processed seed that gave no sample, and why
    images/<id>_f{0,1,2}.jpg   the 3-frame clip, oldest first; f2 is the front image
    snapshots/<id>.pkl.gz      the world snapshot at the keyframe (services.world.WorldSnapshot)
    dataset_card.json / DATASET_CARD.md   counts, seeds, teacher, verification, rejections

Splits come from disjoint seed ranges: train seeds count up from ``train_seed0`` (0),
held-out seeds from ``heldout_seed0`` (1_000_000), until each split has its quota.

- train, ``train_label="verified"`` (default): the same verified label as held-out, so the
  student is trained on the rule it is scored against. A rejected proposal still counts as
  rejected (rate and reason in the card), and its keyframe is relabelled with the best
  feasible strategy; every stored pair is physically verified.
- train, ``train_label="teacher"`` (strict Algorithm 2): a keyframe is kept only if the
  teacher's s* rollout is feasible, with label s*; otherwise the seed goes to
  ``rejections.jsonl`` with the reason.
- heldout labels every keyframe with the *verified label* (:func:`verify.verified_label`):
  s* when feasible, else the best feasible strategy of the outcome table (then every
  strategy is rolled out); keyframes with no feasible strategy are rejected.
- ``--all-strategies`` rolls out every strategy for every keyframe (both splits) and stores
  the outcome table, best feasible strategy and per-strategy regret.

Work is spread over ``--workers`` processes; each result is appended as soon as it arrives,
so an interrupted build resumes (``--resume``) from the seeds already processed.
"""

from __future__ import annotations

import gzip
import json
import logging
import os
import pickle
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from eamp.distill.onpolicy import OnPolicyConfig
from eamp.distill.verify import VerifyConfig
from eamp.provenance import code_version
from shared.files import file_digest, write_atomic

MANIFEST = "manifest.jsonl"
REJECTIONS = "rejections.jsonl"
CARD_JSON = "dataset_card.json"
CARD_MD = "DATASET_CARD.md"
BUILD_CONFIG = "build_config.json"
LOCK = ".writing.lock"
FORMAT_VERSION = 1

log = logging.getLogger(__name__)


class BuildConfig(BaseModel):
    """Everything that defines a dataset build (stored beside it; resume checks it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    version: int = FORMAT_VERSION
    scenario: str = "keyframes"
    teacher: str = "privileged"
    n_train: int = Field(default=2000, ge=0)
    n_heldout: int = Field(default=200, ge=0)
    train_seed0: int = Field(default=0, ge=0)
    heldout_seed0: int = Field(default=1_000_000, ge=0)
    all_strategies: bool = False
    train_label: Literal["verified", "teacher"] = Field(
        default="verified",
        description="verified: s* if feasible, else the best feasible strategy (as held-out); "
        "teacher: s* only if feasible (strict Algorithm 2)",
    )
    verify: VerifyConfig = Field(default_factory=VerifyConfig)
    keyframes: Literal["scripted", "onpolicy"] = Field(
        default="scripted",
        description="scripted: the scripted driver, at the trigger's first firing; onpolicy: "
        "EAMP's loop driven by a student, at one of its later questions (DAgger)",
    )
    student: str | None = Field(default=None, description="onpolicy: the student checkpoint")
    student_sha256_16: str | None = Field(default=None, description="onpolicy: its digest")
    gate: str | None = Field(default=None, description="onpolicy: gate (default: shipped)")
    gate_sha256_16: str | None = Field(default=None, description="onpolicy: its digest")
    onpolicy: OnPolicyConfig = Field(default_factory=OnPolicyConfig)
    controller_sha256_16: str | None = Field(
        default=None,
        description="digest of the configuration of the SMPC that verifies (the packaged "
        "templates.toml); filled in when built, so a resume under another one is refused",
    )

    @model_validator(mode="before")
    @classmethod
    def _onpolicy_seeds(cls, data: Any) -> Any:
        """On-policy builds default to their own seed ranges, disjoint from scripted ones."""
        if isinstance(data, dict) and data.get("keyframes") == "onpolicy":
            data = {"train_seed0": 2_000_000, "heldout_seed0": 4_000_000, **data}
        return data

    @model_validator(mode="after")
    def _student_for_onpolicy(self) -> BuildConfig:
        if self.keyframes == "onpolicy" and not self.student:
            raise ValueError("keyframes=onpolicy needs a student checkpoint (student)")
        return self

    def pinned(self) -> BuildConfig:
        """With the verification controller's digest and the on-policy student's and gate's
        filled in (checked if given)."""
        from services.controller.config import loaded_digest

        controller = loaded_digest()
        if self.controller_sha256_16 not in (None, controller):
            raise ValueError(
                f"controller config digest {controller}, the configuration says "
                f"{self.controller_sha256_16}"
            )
        update: dict[str, str] = {"controller_sha256_16": controller}
        if self.keyframes != "onpolicy":
            return self.model_copy(update=update)
        from services.trigger.settings import DEFAULT_CHECKPOINT as GATE

        for what, path, given in (
            ("student", self.student, self.student_sha256_16),
            ("gate", self.gate or str(GATE), self.gate_sha256_16),
        ):
            assert path is not None
            if not Path(path).is_file():
                raise ValueError(f"{path}: no {what} checkpoint")
            actual = file_digest(path)
            if given not in (None, actual):
                raise ValueError(f"{path}: sha256 {actual}, the configuration says {given}")
            update[f"{what}_sha256_16"] = actual
        return self.model_copy(update=update)


def check_controller(cfg: BuildConfig, root: str | Path) -> None:
    """Refuse to add rollouts to a dataset that another controller configuration verified
    (a dataset from before the digest was recorded is taken as it is)."""
    from services.controller.config import loaded_digest

    now = loaded_digest()
    if cfg.controller_sha256_16 is None:
        log.warning("%s records no controller config digest: not checked", root)
    elif cfg.controller_sha256_16 != now:
        raise ValueError(
            f"{Path(root) / BUILD_CONFIG}: verified under controller config "
            f"{cfg.controller_sha256_16}, the packaged one is now {now}; rebuild the dataset"
        )


def read_build_config(root: str | Path) -> BuildConfig:
    """The settings an existing dataset was built with (``build_config.json``)."""
    cfg_path = Path(root) / BUILD_CONFIG
    if not cfg_path.is_file():
        raise ValueError(f"{cfg_path}: missing (not a dataset built by `eamp dataset build`)")
    raw = json.loads(cfg_path.read_text(encoding="utf-8"))
    raw.setdefault("train_label", "teacher")  # builds before the option were strict
    return BuildConfig.model_validate(raw)


@contextmanager
def dataset_lock(root: Path, create: bool = True) -> Iterator[None]:
    """One writer per dataset directory (a build, or ``eamp dataset outcomes``, which
    rewrites the manifest): a second one is refused instead of losing records."""
    import fcntl

    if create:
        root.mkdir(parents=True, exist_ok=True)
    elif not root.is_dir():
        raise ValueError(f"{root}: no such dataset directory")
    fh = open(root / LOCK, "w")  # noqa: SIM115 (held until the context ends)
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        fh.close()
        if isinstance(exc, BlockingIOError):
            raise ValueError(
                f"{root}: another `eamp dataset build` or `eamp dataset outcomes` is writing to it"
            ) from None
        raise
    try:
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


@dataclass(frozen=True)
class Job:
    split: str
    seed: int


# --- worker side ------------------------------------------------------------------------------
_W: dict[str, Any] = {}


def _init_worker(config_json: str, teacher_kwargs: dict[str, Any] | None = None) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from eamp.distill.teachers import make_teacher
    from services.controller.smpc import SemanticMPC

    cfg = BuildConfig.model_validate_json(config_json)
    _W["cfg"] = cfg
    mpc = SemanticMPC()
    mpc.time_budget_ms = None  # verification must not depend on the machine's load
    _W["mpc"] = mpc
    _W["teacher"] = make_teacher(cfg.teacher, **(teacher_kwargs or {}))
    if cfg.keyframes == "onpolicy":
        from eamp.distill.onpolicy import StudentPolicy, make_trigger

        assert cfg.student is not None
        _W["student"] = StudentPolicy(cfg.student)
        _W["trigger"] = make_trigger(cfg.onpolicy, cfg.gate)


def _sample_id(job: Job) -> str:
    return f"{job.split}-{job.seed:07d}"


def process(job: Job, out_dir: str) -> dict[str, Any]:
    """One seed: keyframe, proposal, verification; writes its files, returns its record."""
    from eamp.distill.keyframes import extract_keyframe
    from eamp.distill.onpolicy import extract_onpolicy_keyframe
    from eamp.distill.verify import best_feasible, regrets, rollout, verified_label
    from shared.messages import STRATEGIES

    cfg: BuildConfig = _W["cfg"]
    t0 = time.perf_counter()
    base = {"split": job.split, "seed": job.seed, "scenario": cfg.scenario}
    try:
        if cfg.keyframes == "onpolicy":
            kf = extract_onpolicy_keyframe(
                job.seed, cfg.scenario, _W["student"], _W["trigger"], _W["mpc"], cfg.onpolicy
            )
        else:
            kf = extract_keyframe(job.seed, cfg.scenario)
    except Exception as exc:  # a broken episode must not stop the build
        return {**base, "status": "rejected", "reason": "error", "detail": repr(exc)[:300]}
    if kf is None:
        return {**base, "status": "rejected", "reason": "no_keyframe", "detail": ""}
    try:
        prop = _W["teacher"].propose(kf)
    except Exception as exc:
        return {**base, "status": "rejected", "reason": "teacher_error", "detail": repr(exc)[:300]}
    mpc, vcfg = _W["mpc"], cfg.verify
    s_star = prop.strategy.value
    results = {s_star: rollout(kf.world, kf.snapshot, mpc, s_star, vcfg)}
    relabel = job.split == "heldout" or cfg.train_label == "verified"
    want_all = cfg.all_strategies or (relabel and not results[s_star].feasible)
    if want_all:
        for s in STRATEGIES:
            if s.value not in results:
                results[s.value] = rollout(kf.world, kf.snapshot, mpc, s, vcfg)
        results = {s.value: results[s.value] for s in STRATEGIES}
    info = {
        **base,
        "variant": kf.variant,
        "map": kf.map_kind,
        "event": kf.event,
        "difficulty": kf.difficulty,
        "teacher": cfg.teacher,
        "teacher_strategy": s_star,
        "teacher_rule": prop.rule,
        "teacher_latency_ms": round(prop.latency_ms, 4),
        "keyframes": cfg.keyframes,
        "query_index": kf.query_index,
        "verification": results[s_star].to_json(),
    }
    if relabel:
        label, source = verified_label(s_star, results)
    else:
        label, source = (s_star, "teacher") if results[s_star].feasible else (None, "none")
    if label is None:
        r = results[s_star]
        return {
            **info,
            "status": "rejected",
            "reason": r.reason,
            "detail": r.detail,
            "seconds": round(time.perf_counter() - t0, 3),
        }
    sid = _sample_id(job)
    out = Path(out_dir)
    images = []
    for k, data in enumerate(kf.clip_jpeg):
        rel = f"images/{sid}_f{k}.jpg"
        (out / rel).write_bytes(data)
        images.append(rel)
    snap_rel = f"snapshots/{sid}.pkl.gz"
    # mtime=0: gzip would store the time of writing, so equal states gave unequal files
    with (
        open(out / snap_rel, "wb") as raw,
        gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=5, mtime=0) as fh,
    ):
        pickle.dump(kf.snapshot, fh, protocol=pickle.HIGHEST_PROTOCOL)
    record = {
        **info,
        "status": "ok",
        "id": sid,
        "tick": kf.tick,
        "time_s": kf.time_s,
        "time_to_conflict_s": kf.time_to_conflict_s,
        "description": kf.description,
        "label": label,
        "label_source": source,
        "teacher_feasible": results[s_star].feasible,
        "front_image": images[-1],
        "clip": images,
        "snapshot": snap_rel,
        "ego": kf.ego.model_dump(mode="json"),
        "objects": kf.objects.model_dump(mode="json"),
        "scene": kf.scene.to_json(),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    if len(results) == len(STRATEGIES):
        record["outcomes"] = {k: r.to_json() for k, r in results.items()}
        record["best_feasible"] = best_feasible(results)
        record["regret"] = regrets(results)
    return record


# --- driver side ------------------------------------------------------------------------------
def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if n == len(path.read_text(encoding="utf-8").splitlines()):
                break  # a torn last line from an interrupted build: ignored (redone)
            raise ValueError(f"{path}:{n}: not valid JSON") from None
    return out


def _jobs(cfg: BuildConfig, done: set[tuple[str, int]], counts: Counter) -> Iterator[Job]:
    """Seeds in order per split, interleaved so both splits progress; skips processed ones."""
    nxt = {"train": cfg.train_seed0, "heldout": cfg.heldout_seed0}
    quota = {"train": cfg.n_train, "heldout": cfg.n_heldout}
    limit = {k: nxt[k] + 20 * max(quota[k], 1) + 100 for k in nxt}
    while True:
        open_splits = [
            k for k in ("heldout", "train") if counts[k] < quota[k] and nxt[k] < limit[k]
        ]
        if not open_splits:
            return
        for split in open_splits:
            seed = nxt[split]
            nxt[split] += 1
            if (split, seed) in done:
                continue
            yield Job(split, seed)


def build_dataset(
    out: Path,
    cfg: BuildConfig,
    *,
    workers: int = 2,
    resume: bool = False,
    teacher_kwargs: dict[str, Any] | None = None,
    on_result: Callable[[dict[str, Any], Counter], None] | None = None,
) -> dict[str, Any]:
    """Build (or resume) the dataset in ``out``; returns the card."""
    out = Path(out)
    cfg = cfg.pinned()
    with dataset_lock(out):
        return _build_locked(out, cfg, workers, resume, teacher_kwargs, on_result)


def _build_locked(
    out: Path,
    cfg: BuildConfig,
    workers: int,
    resume: bool,
    teacher_kwargs: dict[str, Any] | None,
    on_result: Callable[[dict[str, Any], Counter], None] | None,
) -> dict[str, Any]:
    cfg_path = out / BUILD_CONFIG
    if any(p.name != LOCK for p in out.iterdir()):
        if not resume:
            raise FileExistsError(
                f"{out} is not empty: pass --resume to continue it, or a new --out"
            )
        if cfg_path.is_file():
            old = read_build_config(out)
            if old.keyframes == "onpolicy" and old.gate_sha256_16 is None:
                # on-policy builds from before the gate was recorded used the shipped gate
                # (a build records it since, always: pinned() fills it in)
                gate = cfg.gate_sha256_16 if cfg.gate is None else None
                old = old.model_copy(update={"gate_sha256_16": gate})
            if old.controller_sha256_16 is None:
                # built before the controller's digest was recorded: not known, so not
                # compared, and the resumed build does not claim one for the old samples
                log.warning("%s records no controller config digest: not checked", cfg_path)
                cfg = cfg.model_copy(update={"controller_sha256_16": None})
            same = {"n_train", "n_heldout", "student", "gate"}  # models count by their digest
            if old.n_heldout == cfg.n_heldout == 0:
                same.add("heldout_seed0")  # no held-out split either time: its seeds are moot
            a, b = old.model_dump(exclude=same), cfg.model_dump(exclude=same)
            if a != b:
                diff = [k for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)]
                keys = ", ".join(f"{k} {a.get(k)!r}, now {b.get(k)!r}" for k in diff)
                raise ValueError(
                    f"{cfg_path}: the existing build used different settings ({keys}); "
                    "use a new --out"
                )
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "snapshots").mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(cfg.model_dump_json(indent=2), encoding="utf-8")
    records = read_jsonl(out / MANIFEST)
    rejected = read_jsonl(out / REJECTIONS)
    done = {(r["split"], r["seed"]) for r in records + rejected}
    counts = Counter(r["split"] for r in records)
    t0 = time.perf_counter()
    with (
        open(out / MANIFEST, "a", encoding="utf-8") as man,
        open(out / REJECTIONS, "a", encoding="utf-8") as rej,
    ):

        def handle(res: dict[str, Any]) -> None:
            split = res["split"]
            quota = cfg.n_train if split == "train" else cfg.n_heldout
            if res["status"] == "ok":
                if counts[split] >= quota:
                    return  # an in-flight extra beyond the quota: not kept
                counts[split] += 1
                man.write(json.dumps(res, sort_keys=True) + "\n")
                man.flush()
            else:
                rej.write(json.dumps(res, sort_keys=True) + "\n")
                rej.flush()
            if on_result is not None:
                on_result(res, counts)

        gen = _jobs(cfg, done, counts)
        if workers <= 1:
            _init_worker(cfg.model_dump_json(), teacher_kwargs)
            try:
                for job in gen:
                    handle(process(job, str(out)))
            finally:
                _W.pop("teacher").close()
        else:
            from eamp.distill.pool import fork_pool

            with fork_pool(workers, _init_worker, (cfg.model_dump_json(), teacher_kwargs)) as pool:
                # bounded window: results are handled in submission (seed) order, so the
                # kept samples do not depend on which worker finished first
                pending: deque[Any] = deque()

                def submit() -> None:
                    job = next(gen, None)
                    if job is not None:
                        pending.append(pool.apply_async(process, (job, str(out))))

                for _ in range(2 * workers):
                    submit()
                while pending:
                    handle(pending.popleft().get())
                    submit()
    _prune_orphans(out)
    card = write_card(out, cfg, seconds=time.perf_counter() - t0)
    return card


def _prune_orphans(out: Path) -> None:
    """Remove files of samples that were produced beyond a quota (not in the manifest)."""
    keep = {r["id"] for r in read_jsonl(out / MANIFEST)}
    for sub in ("images", "snapshots"):
        for p in (out / sub).iterdir():
            sid = p.name.split("_f")[0].split(".pkl")[0]
            if sid not in keep:
                p.unlink()


def _student_card(cfg: BuildConfig) -> dict[str, Any]:
    """The driving student by path, file digest and weights digest (the file's digest also
    covers its training card, so a rebuilt student is recognised by its weights)."""
    out: dict[str, Any] = {"path": cfg.student, "sha256_16": cfg.student_sha256_16}
    # only while the file is still the one the build pinned (it may have been replaced since)
    path = cfg.student
    if path and Path(path).is_file() and file_digest(path) == cfg.student_sha256_16:
        from services.strategy.student import load_checkpoint

        try:
            out["weights_sha256_16"] = load_checkpoint(path).weights_digest
        except Exception as exc:  # the card must not fail a finished build
            log.warning("%s: no weights digest for the card (%s)", path, exc)
    return out


def _code_versions(out: Path) -> list[str]:
    """Every code version that wrote to the dataset, oldest first (a resume may be run by
    newer code; a card from before versions were recorded counts as ``unknown``)."""
    try:
        old = json.loads((out / CARD_JSON).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        old = None
    seen = [] if old is None else list(old.get("code_versions") or ["unknown"])
    now = code_version()
    return seen if now in seen else [*seen, now]


def write_card(out: Path, cfg: BuildConfig, seconds: float | None = None) -> dict[str, Any]:
    records = read_jsonl(out / MANIFEST)
    rejected = read_jsonl(out / REJECTIONS)
    versions = _code_versions(out)
    card: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "scenario": cfg.scenario,
        "teacher": cfg.teacher,
        "verification": cfg.verify.model_dump(),
        "all_strategies": cfg.all_strategies,
        "keyframes": cfg.keyframes,
        "student": None if cfg.keyframes == "scripted" else _student_card(cfg),
        "gate": None
        if cfg.keyframes == "scripted"
        else {"path": cfg.gate or "(shipped)", "sha256_16": cfg.gate_sha256_16},
        "onpolicy": None if cfg.keyframes == "scripted" else cfg.onpolicy.model_dump(),
        "controller_sha256_16": cfg.controller_sha256_16,
        "code_version": versions[-1],
        "code_versions": versions,
        "label_rule": {
            "train": "teacher s* kept only if its closed-loop rollout is feasible (Algorithm 2)"
            if cfg.train_label == "teacher"
            else "teacher s* if feasible, else the best feasible strategy by rollout score",
            "heldout": "teacher s* if feasible, else the best feasible strategy by rollout score",
        },
        "splits": {},
        "build_seconds_last_run": None if seconds is None else round(seconds, 1),
    }
    for split in ("train", "heldout"):
        rs = [r for r in records if r["split"] == split]
        rj = [r for r in rejected if r["split"] == split]
        proposals = [r for r in rs] + [r for r in rj if "teacher_strategy" in r]
        infeasible = [r for r in proposals if not r["verification"]["feasible"]]
        seeds = sorted(r["seed"] for r in rs + rj)
        card["splits"][split] = {
            "samples": len(rs),
            "seeds_processed": len(seeds),
            "seed_range": [seeds[0], seeds[-1]] if seeds else None,
            "per_label": dict(sorted(Counter(r["label"] for r in rs).items())),
            "per_teacher_strategy": dict(
                sorted(Counter(r["teacher_strategy"] for r in proposals).items())
            ),
            "per_map": dict(sorted(Counter(r["map"] for r in rs).items())),
            "per_difficulty": dict(sorted(Counter(r["difficulty"] for r in rs).items())),
            "per_event": dict(sorted(Counter(r["event"] for r in rs).items())),
            "per_label_source": dict(sorted(Counter(r["label_source"] for r in rs).items())),
            "proposals_verified": len(proposals),
            "proposals_rejected": len(infeasible),
            "proposal_rejection_rate": round(len(infeasible) / len(proposals), 4)
            if proposals
            else 0.0,
            "rejection_reasons": dict(
                sorted(Counter(r["verification"]["reason"] for r in infeasible).items())
            ),
            "seeds_without_sample": dict(sorted(Counter(r["reason"] for r in rj).items())),
            "rejected_by_teacher_strategy": dict(
                sorted(Counter(r["teacher_strategy"] for r in infeasible).items())
            ),
        }
    write_atomic(out / CARD_JSON, json.dumps(card, indent=2, sort_keys=True))  # (no newline)
    write_atomic(out / CARD_MD, card_markdown(card))
    return card


def card_markdown(card: dict[str, Any]) -> str:
    v = card["verification"]
    lines = [
        "# EAMP distillation dataset card",
        "",
        f"- scenario mix: `{card['scenario']}` (highway-like and urban-like maps)",
        f"- teacher: `{card['teacher']}`",
        f"- verification: SMPC closed loop for {v['horizon_s']} s, "
        + (
            "one solve per world tick"
            if v["control_every"] == 1
            else f"one solve every {v['control_every']} world ticks"
        )
        + "; feasible = no collision, no road departure, min TTC >= "
        f"{v['min_ttc_s']} s, clearance >= {v['min_clearance_m']} m, no stagnation "
        f"(< {v['stagnation_min_m']} m in the last {v['stagnation_window_s']} s)"
        + (
            "; the strategy holds for the whole rollout"
            if v.get("release_after_event_s") is None
            else f"; the nominal template takes over {v['release_after_event_s']} s after the "
            "scene's anomalies end (and no earlier than that after the keyframe)"
        ),
        f"- controller config: `{card.get('controller_sha256_16')}` (digest); code: "
        + ", ".join(f"`{v}`" for v in card.get("code_versions") or ["unknown"]),
        f"- all strategies rolled out: {card['all_strategies']}",
        f"- keyframes: {card.get('keyframes', 'scripted')}"
        + (
            f" (DAgger: EAMP's loop driven by student {card['student']['sha256_16']}"
            + (
                f" (weights {card['student']['weights_sha256_16']})"
                if card["student"].get("weights_sha256_16")
                else ""
            )
            + " and gate "
            f"{(card.get('gate') or {}).get('sha256_16')}, "
            f"keyframe = one of its questions 1..{card['onpolicy']['max_query']})"
            if card.get("student")
            else " (scripted driver, the trigger's first firing)"
        ),
        f"- train label: {card['label_rule']['train']}",
        f"- held-out label: {card['label_rule']['heldout']}",
        "",
    ]
    for split, s in card["splits"].items():
        if not s["seeds_processed"]:  # e.g. an extra on-policy round built with --n-heldout 0
            lines += [f"## {split}", "", "- none (0 samples asked for, no seeds processed)", ""]
            continue
        lines += [
            f"## {split}",
            "",
            f"- samples: {s['samples']} (seeds {s['seed_range'][0]}..{s['seed_range'][1]}, "
            f"{s['seeds_processed']} processed)",
            f"- teacher proposals verified: {s['proposals_verified']}, rejected "
            f"{s['proposals_rejected']} ({100 * s['proposal_rejection_rate']:.1f} %): "
            f"{s['rejection_reasons']}",
            f"- rejected proposals by strategy: {s['rejected_by_teacher_strategy']}",
            f"- seeds without a sample: {s['seeds_without_sample']}",
            f"- per label: {s['per_label']}",
            f"- per map: {s['per_map']}",
            f"- per difficulty: {s['per_difficulty']}",
            f"- per event: {s['per_event']}",
            f"- label source: {s['per_label_source']}",
            "",
        ]
    return "\n".join(lines)
