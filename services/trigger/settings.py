"""Settings of the trigger service (env prefix ``EAMP_TRIGGER_``), validated at start-up."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from services.trigger.latency import LatencyProfile
from shared.messages import EventKind
from shared.settings import ServiceSettings, clean_key, csv_list, no_url_credentials
from shared.vlm.openai_chat import MaxTokensField
from shared.vlm.qwen import DEVICE_PATTERN, DType

HERE = Path(__file__).resolve().parent
DEFAULT_PROMPT = HERE / "prompts" / "pcset.txt"
DEFAULT_CHECKPOINT = HERE / "checkpoints" / "compact.pt"


class TriggerSettings(ServiceSettings):
    """How the trigger decides *when* to reason: policy, gate backend, rate, filter."""

    model_config = SettingsConfigDict(
        env_prefix="EAMP_TRIGGER_", env_nested_delimiter="__", extra="ignore"
    )

    policy: str = Field(
        "pcset",
        description="none (RDA), periodic (PCS), confidence (OCP), pcset (EAMP), or one a "
        "plug-in registers (register_policy)",
    )
    backend: str = Field("compact", description="gate backend of pcset: compact, hf-vlm, openai")
    rate_hz: float = Field(3.0, gt=0.0, le=20.0, description="max evaluations per sim second")
    clip_stride_ticks: int = Field(3, ge=1, description="ticks between the 3 frames of a clip")
    k: int = Field(3, ge=1, description="temporal filter window K (eq. 7)")
    m: int = Field(2, ge=1, description="temporal filter threshold m (eq. 7)")
    kinds: Annotated[list[EventKind], NoDecode] = Field(
        default_factory=lambda: list(EventKind), description="event kinds that count (compact)"
    )
    threshold: float = Field(0.8, gt=0.0, lt=1.0, description="compact: probability threshold")
    latency: str = Field("measured", description="latency profile: measured, paper or <ms>")
    period_s: float = Field(5.0, gt=0.0, description="periodic policy: trigger every N s")
    confidence_threshold: float = Field(0.8, ge=0.0, le=1.0, description="confidence policy C")
    prompt_file: Path = Field(DEFAULT_PROMPT, description="PC-SET prompt (hf-vlm, openai)")
    checkpoint: Path = Field(DEFAULT_CHECKPOINT, description="compact gate checkpoint")
    hf_model_path: Path | None = Field(None, description="local Qwen3-VL directory (hf-vlm)")
    hf_adapter_path: Path | None = Field(None, description="optional LoRA adapter (hf-vlm)")
    hf_dtype: DType = Field("float32", description="hf-vlm: weights' dtype")
    hf_device: str = Field(
        "auto", pattern=DEVICE_PATTERN, description="hf-vlm: auto, cpu, cuda[:N], mps"
    )
    hf_max_pixels: int | None = Field(
        None, ge=1, description="hf-vlm: cap on the resized image area (default: the adapter's)"
    )
    max_new_tokens: int = Field(32, ge=1, le=512)
    openai_base_url: str = "http://127.0.0.1:8001/v1"  # 8000: the strategy service
    openai_model: str = "Qwen/Qwen3-VL-2B-Instruct"
    openai_api_key: SecretStr = SecretStr("")
    openai_timeout_s: float = Field(5.0, gt=0.0)
    openai_retries: int = Field(0, ge=0)
    openai_backoff_s: float = Field(0.2, ge=0.0)
    openai_json_schema: bool = Field(False, description="ask for structured (JSON) output")
    openai_extra_body: dict[str, Any] = Field(
        default_factory=dict,
        description="JSON merged into every request body; null removes a field (e.g. "
        '{"temperature": null} for a model that takes only its default)',
    )
    openai_max_tokens_as: MaxTokensField = Field(
        "auto",
        description="the body field of the answer's token limit; auto: max_completion_tokens "
        "for api.openai.com, max_tokens elsewhere",
    )
    lockstep_wait_s: float = Field(
        2.0, gt=0.0, description="wall-clock wait for a tick's frame/objects before going on"
    )
    torch_threads: int = Field(1, ge=1, le=16)

    @field_validator("latency")
    @classmethod
    def _latency_ok(cls, v: str) -> str:
        LatencyProfile.parse(v)
        return v

    _kinds_csv = field_validator("kinds", mode="before")(csv_list)
    _one_word_key = field_validator("openai_api_key", mode="before")(clean_key)
    _no_url_credentials = field_validator("openai_base_url")(no_url_credentials)

    @model_validator(mode="after")
    def _m_le_k(self) -> TriggerSettings:
        if self.m > self.k:
            raise ValueError(f"EAMP_TRIGGER_M ({self.m}) must be <= EAMP_TRIGGER_K ({self.k})")
        return self

    def latency_profile(self) -> LatencyProfile:
        return LatencyProfile.parse(self.latency)
