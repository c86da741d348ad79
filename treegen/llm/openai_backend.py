"""An LLMBackend for any OpenAI-compatible chat-completions server (OpenAI, vLLM, Ollama, llama.cpp, ...).

The API key comes from the environment only: `HIERSLAM_LLM_API_KEY`, else `OPENAI_API_KEY`. Local servers
that need no key get a placeholder. The key is handed to the SDK client and nowhere else: it is not an
attribute of the backend, not part of any request, cache entry, tree or message; it and the credentials of the
base URL (user:password, query values) are registered with `treegen.redact`, so no message or log shows them
even when a server echoes them.

Retries are done here rather than by the SDK (its `max_retries` is 0) so the policy is explicit: timeouts,
connection errors, HTTP 408/409/429 and 5xx are retried up to `max_retries` times with exponential backoff
(`backoff_s`, 2x, 4x, ... capped at `max_backoff_s`); any other HTTP error fails at once.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

import openai

from treegen.errors import TreegenError
from treegen.llm.base import LLMRequest
from treegen.redact import redact, register_secret, register_url_secrets

API_KEY_ENV_VARS = ("HIERSLAM_LLM_API_KEY", "OPENAI_API_KEY")
# Sent when no key is set: OpenAI rejects it with HTTP 401 (reported with the variable names to set),
# local servers ignore it.
NO_KEY_PLACEHOLDER = "no-key-set"
RETRYABLE_STATUS = frozenset({408, 409, 429})


def api_key_from_env() -> str:
    """The key from the environment (registered as a secret, so no message shows it), else the placeholder."""
    for var in API_KEY_ENV_VARS:
        value = os.environ.get(var, "").strip()
        if value:
            register_secret(value)
            return value
    return NO_KEY_PLACEHOLDER


def is_retryable(exc: openai.APIError) -> bool:
    if isinstance(exc, openai.APIConnectionError):  # includes APITimeoutError
        return True
    if isinstance(exc, openai.APIStatusError):
        return exc.status_code in RETRYABLE_STATUS or exc.status_code >= 500
    return False


def excerpt(text: str, limit: int = 200) -> str:
    """`text` on one line, redacted, cut to `limit` characters (saying how long it was)."""
    flat = " ".join(redact(text).split())
    if not flat:
        return "an empty body"
    return repr(flat) if len(flat) <= limit else f"{flat[:limit]!r}... ({len(text)} characters)"


def chat_content(body: str) -> str | None:
    """The answer text of a chat-completion JSON body ("" when it has none); None if it is not one."""
    try:
        data = json.loads(body)
    except (ValueError, RecursionError):
        return None
    choices = data.get("choices") if isinstance(data, dict) else None
    if not isinstance(choices, list):
        return None
    if not choices:
        return ""
    message = choices[0].get("message") if isinstance(choices[0], dict) else None
    content = message.get("content") if isinstance(message, dict) else None
    if content is None:
        return "" if isinstance(message, dict) else None
    return content if isinstance(content, str) else None


def describe_error(exc: openai.APIError) -> str:
    if isinstance(exc, openai.APITimeoutError):
        return "the request timed out"
    if isinstance(exc, openai.APIConnectionError):
        return f"cannot connect ({exc.__cause__ or exc.message})"
    if isinstance(exc, openai.APIStatusError):
        return f"HTTP {exc.status_code}: {excerpt(exc.message, limit=300)}"
    return redact(str(exc))


class OpenAIBackend:
    """Chat completions in JSON-object mode, one user message per request, temperature from the request."""

    name = "openai"

    def __init__(
        self,
        model: str,
        base_url: str | None = None,
        timeout_s: float = 120.0,
        max_retries: int = 4,
        backoff_s: float = 1.0,
        max_backoff_s: float = 30.0,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if max_retries < 0 or timeout_s <= 0 or backoff_s < 0:
            raise ValueError("max_retries and backoff_s must be >= 0 and timeout_s > 0")
        self.model = model
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self._sleep = sleep
        register_url_secrets(base_url)
        self._client = openai.OpenAI(
            api_key=api_key_from_env(), base_url=base_url, timeout=timeout_s, max_retries=0
        )
        register_url_secrets(str(self._client.base_url))  # also $OPENAI_BASE_URL
        self.base_url = redact(str(self._client.base_url))  # for messages

    def backoff(self, retry: int) -> float:
        """Seconds to wait before retry number `retry` (0-based)."""
        return min(self.backoff_s * 2.0**retry, self.max_backoff_s)

    def complete(self, request: LLMRequest) -> str:
        attempts = self.max_retries + 1
        attempt = 0
        while True:
            try:
                raw = self._client.chat.completions.with_raw_response.create(
                    model=request.model,
                    messages=[{"role": "user", "content": request.prompt}],
                    temperature=request.temperature,
                    response_format={"type": "json_object"},
                )
            except openai.AuthenticationError as exc:
                raise TreegenError(
                    f"LLM server {self.base_url} rejected the API key (HTTP {exc.status_code}); "
                    f"set {' or '.join(API_KEY_ENV_VARS)}"
                ) from None
            except openai.APIError as exc:
                if not is_retryable(exc):
                    raise TreegenError(
                        f"LLM server {self.base_url} failed the {request.stage!r} request for model "
                        f"{request.model!r}: {describe_error(exc)}"
                    ) from None
                attempt += 1
                if attempt == attempts:
                    raise TreegenError(
                        f"LLM server {self.base_url} failed the {request.stage!r} request {attempts} times "
                        f"(timeout {self.timeout_s:g} s); last error: {describe_error(exc)}"
                    ) from None
                self._sleep(self.backoff(attempt - 1))
                continue
            return self._content(raw.http_response, request)

    def _content(self, response: Any, request: LLMRequest) -> str:
        """The answer text of a 2xx response (the SDK's httpx response object); a body that is not a chat
        completion is a TreegenError."""
        content = chat_content(response.text)
        if content is None:
            raise TreegenError(
                f"LLM server {self.base_url} answered the {request.stage!r} request with HTTP "
                f"{response.status_code} but not a chat completion (content type "
                f"{response.headers.get('content-type', 'none')!r}): {excerpt(response.text)}; "
                "is --base-url the server's OpenAI-compatible endpoint (often ending in /v1)?"
            )
        return content
