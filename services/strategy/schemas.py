"""REST request/response models (pydantic); the bus uses shared.messages directly."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from shared.messages import EgoState, ObjectList, Strategy

# a real 16x16 grey PNG (the smallest size accepted): the spec's example is a request the
# service answers with 200, so /docs "Try it out" and schema-driven clients start from one
EXAMPLE_IMAGE_B64 = (
    "iVBORw0KGgoAAAANSUhEUgAAABAAAAAQCAIAAACQkWg2AAAAGUlEQVR42mOMiopiIAUw"
    "MZAIRjWMahg6GgBtAQEuFSRqdgAAAABJRU5ErkJggg=="
)


class StrategyRequest(BaseModel):
    """``POST /v1/strategy``: the paper's eq. 9 inputs (I_t, x_t) plus the trigger's text."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "image_b64": EXAMPLE_IMAGE_B64,
                    "ego": {
                        "sim_time_s": 12.3,
                        "tick": 246,
                        "x_m": 10.0,
                        "y_m": 2.0,
                        "yaw_rad": 0.0,
                        "speed_mps": 4.2,
                    },
                    "description": "pedestrian stepping onto the road from the right",
                }
            ]
        },
    )

    image_b64: str = Field(
        min_length=1, description="front camera image I_t: base64 JPEG or PNG (data URL ok)"
    )
    clip_b64: list[str] = Field(
        default_factory=list,
        max_length=3,
        description="optional 3-frame clip (newest first), same size as the image; the "
        "teacher sees it instead of the single image (the students see the image only)",
    )
    ego: EgoState = Field(description="ego state x_t (shared.messages.EgoState)")
    description: str = Field(default="", max_length=4000, description="trigger anomaly text y_c")
    objects: ObjectList | None = Field(
        default=None,
        description="tracked objects of the same tick (shared.messages.ObjectList); the "
        "compact student reads the nearest ones ahead, VLM backends ignore them",
    )
    backend: str | None = Field(
        default=None, max_length=64, description="override the selected backend"
    )


class StrategyResponse(BaseModel):
    """One decision; ``fallback`` says why, when the asked backend did not answer."""

    strategy: Strategy
    confidence: float = Field(ge=0.0, le=1.0)
    rationale: str
    backend: str = Field(description="who answered: a backend name or 'keep'")
    model: str
    latency_ms: float = Field(description="by the latency profile (measured or paper)")
    compute_ms: float = Field(description="measured wall time of this decision")
    requested_backend: str
    fallback: str | None = None
    probabilities: dict[str, float] | None = None


class StrategyInfo(BaseModel):
    name: Strategy
    meaning: str
    template: dict[str, Any] | None = Field(
        default=None, description="the controller's template (theta, path rule), if readable"
    )


class StrategySet(BaseModel):
    strategies: list[StrategyInfo]


class ErrorBody(BaseModel):
    detail: str


class FieldError(BaseModel):
    loc: list[str | int] = Field(description='where, e.g. ["body", "ego", "sim_time_s"]')
    msg: str
    type: str = Field(description="pydantic's error type, e.g. missing, finite_number")


class ValidationErrorBody(ErrorBody):
    """A 422: ``detail`` says it in one line, ``errors`` lists each field (errors.py)."""

    errors: list[FieldError]


class Readiness(BaseModel):
    """``GET /readyz``: the same body with 200 (ready) and 503 (not ready, ``reason`` says why)."""

    ready: bool
    backend: str = Field(description="the selected backend")
    reason: str | None = Field(description="why it is not ready; null when ready")
    degraded: bool = Field(description="ready, but the selected backend's last answer failed")
    backends: list[dict[str, Any]] = Field(
        description="each loaded backend's status with its failed_in_a_row"
    )
