"""Settings of the strategy service (env prefix ``EAMP_STRATEGY_``; token: ``EAMP_API_TOKEN``).

Built at the entry point (or by a test) and handed to :func:`services.strategy.main.create_app`;
nothing reads the environment at import time.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

import httpx
from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    field_validator,
    model_validator,
)
from pydantic_settings import NoDecode, SettingsConfigDict

from shared.settings import ServiceSettings, clean_key, csv_list, no_url_credentials
from shared.vlm.openai_chat import MaxTokensField
from shared.vlm.qwen import DEVICE_PATTERN, DType

PACKAGE_DIR = Path(__file__).resolve().parent
DEFAULT_CHECKPOINT = PACKAGE_DIR / "checkpoints" / "compact_student.pt"
DEFAULT_PROMPT = PACKAGE_DIR / "prompts" / "strategy.txt"
DEFAULT_TEMPLATES = PACKAGE_DIR.parent / "controller" / "templates.toml"


class LatencyProfile(BaseModel):
    """Fixed latencies per backend kind (ms); ``measured`` uses real wall time instead."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    student_ms: float = Field(default=1701.0, ge=0.0)
    teacher_ms: float = Field(default=11569.0, ge=0.0)


PROVIDER_URLS = {
    "gemini": "https://generativelanguage.googleapis.com",
    "openai": "https://api.openai.com/v1",
}


class TeacherSettings(BaseModel):
    """The cloud teacher proxy (``teacher`` backend)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    provider: Literal["gemini", "openai"] = "gemini"
    base_url: str = Field(default="", description="empty: the provider's public endpoint")
    model: str = "gemini-3.6-flash"
    api_key: SecretStr = SecretStr("")
    timeout_s: float = Field(default=20.0, gt=0.0, description="per attempt")
    retries: int = Field(default=2, ge=0, le=10)
    backoff_s: float = Field(default=0.5, ge=0.0)
    deadline_s: float = Field(
        default=25.0,
        gt=0.0,
        description="for the whole call, attempts and pauses together: a teacher that accepts "
        "connections but never answers then falls back within it, before the controller's "
        "lockstep wait (30 s) gives up on the answer",
    )
    max_tokens: int = Field(
        default=256,
        ge=16,
        description="OpenAI-compatible: the answer's token limit (Gemini: set maxOutputTokens "
        "in extra_generation_config; a thinking model counts its thoughts in it)",
    )
    max_tokens_as: MaxTokensField = Field(
        default="auto",
        description="OpenAI-compatible: the body field of max_tokens; auto: "
        "max_completion_tokens for api.openai.com (its reasoning models refuse max_tokens), "
        "max_tokens elsewhere",
    )
    extra_body: dict[str, Any] = Field(
        default_factory=dict,
        description="OpenAI-compatible: JSON merged into every request body; null removes a "
        'field (e.g. {"temperature": null} for a model that takes only its default)',
    )
    extra_generation_config: dict[str, Any] = Field(
        default_factory=dict,
        description='Gemini: JSON merged into generationConfig (e.g. {"maxOutputTokens": 1024, '
        '"thinkingConfig": {"thinkingLevel": "low"}}); null removes a field',
    )

    @field_validator("base_url")
    @classmethod
    def _url(cls, v: str) -> str:
        if not v:
            return v
        no_url_credentials(v)  # first: a parse error would quote the URL
        try:
            url = httpx.URL(v)
        except httpx.InvalidURL as exc:
            raise ValueError(f"not a URL ({exc}); e.g. http://127.0.0.1:8001/v1") from None
        if url.scheme not in ("http", "https") or not url.host:
            raise ValueError(
                "an http:// or https:// URL with a host, e.g. http://127.0.0.1:8001/v1"
            )
        return v

    _one_word_key = field_validator("api_key", mode="before")(clean_key)

    @model_validator(mode="after")
    def _gemini_root(self) -> TeacherSettings:
        path = httpx.URL(self.base_url).path if self.base_url else ""
        if self.provider == "gemini" and ("/v1beta" in path or "/models" in path):
            raise ValueError(
                f"base_url {self.base_url!r}: give the Gemini server's root (e.g. "
                "https://generativelanguage.googleapis.com); the client adds "
                "/v1beta/models/<model>:generateContent"
            )
        if self.provider == "gemini" and self.model.startswith("models/"):
            raise ValueError(f"model {self.model!r}: without the 'models/' prefix")
        return self

    @model_validator(mode="after")
    def _deadline_fits_an_attempt(self) -> TeacherSettings:
        if self.deadline_s < self.timeout_s:
            raise ValueError(
                f"deadline_s ({self.deadline_s:g} s) is below timeout_s ({self.timeout_s:g} s), "
                "so no attempt could take its timeout: raise EAMP_STRATEGY_TEACHER__DEADLINE_S "
                "with EAMP_STRATEGY_TEACHER__TIMEOUT_S"
            )
        return self

    def resolved_base_url(self) -> str:
        return self.base_url or PROVIDER_URLS[self.provider]


class StrategySettings(ServiceSettings):
    """Everything the service reads; every field is an ``EAMP_STRATEGY_<NAME>`` variable."""

    model_config = SettingsConfigDict(
        env_prefix="EAMP_STRATEGY_",
        env_nested_delimiter="__",
        extra="ignore",
        validate_by_name=True,
        validate_by_alias=True,
    )

    backend: str = Field(default="compact", description="selected backend (registry name)")
    fallback: str = Field(
        default="keep",
        description="when the backend fails to answer: another backend's name, 'keep' (the "
        "current strategy) or 'none' (an error)",
    )
    preload: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="extra backends loaded at start-up for overrides (comma-separated)",
    )
    checkpoint_path: Path = DEFAULT_CHECKPOINT
    model_path: Path | None = Field(default=None, description="hf-lora: local VLM directory")
    adapter_path: Path | None = Field(default=None, description="hf-lora: PEFT adapter directory")
    prompt_path: Path = DEFAULT_PROMPT
    templates_path: Path | None = Field(
        default_factory=lambda: Path(
            os.environ.get("EAMP_CONTROLLER_TEMPLATES") or DEFAULT_TEMPLATES
        ),
        description="controller templates shown by /v1/strategies (default: the controller's "
        "own, EAMP_CONTROLLER_TEMPLATES or the packaged templates.toml)",
    )
    max_new_tokens: int = Field(default=16, ge=1, le=512)
    hf_system: str | None = Field(default=None, description="hf-lora: system prompt, if any")
    hf_dtype: DType = Field(default="float32", description="hf-lora: weights' dtype")
    hf_device: str = Field(
        default="auto", pattern=DEVICE_PATTERN, description="hf-lora: auto, cpu, cuda[:N], mps"
    )
    hf_max_pixels: int | None = Field(
        default=None,
        ge=1,
        description="hf-lora: cap on the resized image area (default: the adapter's own)",
    )
    teacher: TeacherSettings = Field(default_factory=TeacherSettings)
    latency_profile: Literal["measured", "paper"] = "measured"
    paper_latency: LatencyProfile = Field(default_factory=LatencyProfile)
    torch_threads: int = Field(default=1, ge=1, le=64)
    require_ready: bool = Field(
        default=False,
        description="exit (status 3) when the selected backend cannot load, instead of "
        "staying up and not ready: the experiment runner sets it, since an episode without "
        "the method's model measures nothing",
    )

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024)
    image_min_px: int = Field(default=16, ge=1)
    image_max_px: int = Field(default=4096, ge=16)
    api_token: SecretStr | None = Field(
        default=None,
        # the name the docs give, and the EAMP_STRATEGY_ one every other setting has (a bare
        # API_TOKEN of some other program's is not ours); api_token= by name in code
        validation_alias=AliasChoices("EAMP_API_TOKEN", "EAMP_STRATEGY_API_TOKEN"),
        description="when set, /v1/* and /metrics need 'Authorization: Bearer <token>'",
    )

    bus: bool = Field(default=True, description="run the Zenoh node beside the HTTP server")
    mode: Literal["auto", "lockstep", "realtime"] = Field(
        default="auto", description="auto follows WorldTick.mode (lockstep until one is seen)"
    )
    wait_timeout_s: float = Field(
        default=5.0, gt=0.0, description="lockstep: wall time to wait for a tick's inputs"
    )
    requery_s: float = Field(
        default=3.0,
        ge=0.0,
        description="while the trigger stays on, ask again after this many sim seconds (0: only "
        "on a rising edge); a persistent anomaly otherwise keeps its first answer for good",
    )
    requery_on_kind: bool = Field(
        default=True,
        description="while the trigger stays on, ask again when its description names a "
        "different event kind (a second anomaly)",
    )

    @field_validator("backend", "fallback")
    @classmethod
    def _lower(cls, v: str) -> str:
        return v.strip().lower()

    _split = field_validator("preload", mode="before")(csv_list)

    _one_word_token = field_validator("api_token", mode="before")(clean_key)

    @field_validator("api_token")
    @classmethod
    def _empty_token_is_none(cls, v: SecretStr | None) -> SecretStr | None:
        return None if v is None or not v.get_secret_value() else v

    def backends_to_load(self) -> list[str]:
        """Selected backend, the fallback backend (if a name) and the preloads, in order."""
        names = [self.backend]
        if self.fallback not in ("keep", "none"):
            names.append(self.fallback)
        names.extend(p.strip().lower() for p in self.preload)
        return list(dict.fromkeys(names))
