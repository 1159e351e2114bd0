"""``openai``: any OpenAI-compatible chat-completions server (vLLM, SGLang, Ollama).

The 3 clip frames are sent as 3 JPEG image parts with the prompt from the prompt file.
Errors, timeouts and garbage answers are raw 0, counted in ``stats`` (``timeout``,
``connection_error``, ``http_error``, ``bad_response``, ``unparseable``, ``error``) and
logged; the service keeps running. The API key comes from settings as a secret and is
never logged or repr'd.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from services.trigger.backends.base import GateBackend, GateResult
from services.trigger.clip import Clip
from services.trigger.parse import GATE_JSON_SCHEMA
from services.trigger.prompts import load_prompt

if TYPE_CHECKING:
    from services.trigger.settings import TriggerSettings

JSON_MIN_TOKENS = 96  # {"anomaly": 1, "description": "..."} with a short description


class OpenAIGate(GateBackend):
    name = "openai"

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str,
        prompt: str,
        timeout_s: float = 5.0,
        retries: int = 0,
        backoff_s: float = 0.2,
        json_schema: bool = False,
        max_tokens: int = 64,
        extra_body: dict[str, Any] | None = None,
        max_tokens_as: str = "auto",
    ) -> None:
        super().__init__()
        self.base_url = base_url
        self.model = model
        self._api_key = api_key
        self.prompt = prompt
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.json_schema = json_schema
        self.max_tokens = max_tokens
        self.extra_body = dict(extra_body or {})
        self.max_tokens_as = max_tokens_as
        self._http = None
        self._client = None
        self.last_answer = ""

    def __repr__(self) -> str:
        return f"OpenAIGate(base_url={self.base_url!r}, model={self.model!r}, api_key=***)"

    @classmethod
    def from_settings(cls, s: TriggerSettings) -> OpenAIGate:
        return cls(
            s.openai_base_url,
            s.openai_model,
            s.openai_api_key.get_secret_value(),
            load_prompt(s.prompt_file),
            s.openai_timeout_s,
            s.openai_retries,
            s.openai_backoff_s,
            s.openai_json_schema,
            # a JSON answer spends tokens on its keys: a cut one does not parse
            max(JSON_MIN_TOKENS if s.openai_json_schema else 16, s.max_new_tokens),
            s.openai_extra_body,
            s.openai_max_tokens_as,
        )

    def _ensure_client(self):
        if self._client is None:
            import httpx

            from shared.vlm.openai_chat import OpenAIChatClient

            self._http = httpx.AsyncClient()
            self._client = OpenAIChatClient(
                base_url=self.base_url,
                model=self.model,
                api_key=self._api_key,
                http=self._http,
                timeout_s=self.timeout_s,
                retries=self.retries,
                backoff_s=self.backoff_s,
                extra_body=self.extra_body,
                max_tokens_as=self.max_tokens_as,
            )
        return self._client

    async def evaluate(self, clip: Clip) -> GateResult:
        from shared.vlm.errors import (
            VLMBadResponse,
            VLMConnectionError,
            VLMError,
            VLMHTTPError,
            VLMTimeout,
            VLMTruncated,
        )

        client = self._ensure_client()
        images = [f.to_jpeg() for f in clip.frames]
        try:
            answer = await client.complete(
                self.prompt,
                images,
                json_schema=GATE_JSON_SCHEMA if self.json_schema else None,
                max_tokens=self.max_tokens,
            )
        except VLMTimeout as exc:
            return self._unusable("timeout", str(exc))
        except VLMConnectionError as exc:
            return self._unusable("connection_error", str(exc))
        except VLMHTTPError as exc:
            return self._unusable("http_error", str(exc))
        except VLMTruncated as exc:
            if self.json_schema or not exc.text:  # a cut JSON object does not parse
                return self._unusable("bad_response", str(exc))
            answer = exc.text  # "1: a car brakes ha": the bit and most of the description
        except VLMBadResponse as exc:
            return self._unusable("bad_response", str(exc))
        except VLMError as exc:
            return self._unusable("error", str(exc))
        except Exception as exc:  # a transport surprise must not stop the service
            return self._unusable("error", f"{type(exc).__name__}: {exc}")
        return self._from_answer(answer)

    async def aclose(self) -> None:
        if self._http is not None:
            http, self._http, self._client = self._http, None, None
            await http.aclose()
