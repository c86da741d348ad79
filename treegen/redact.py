"""Secrets never reach a message or a log: every text shown to the user goes through `redact`.

`redact` replaces the values registered with `register_secret` (the API key, the credentials of `--base-url`),
and whatever looks like a credential in any text: the user:password part of a URL, the values of its query
parameters, `Bearer`/`Basic` authorization values and OpenAI-style `sk-...` keys. The CLIs pass every error
and progress message through it, and `redact_logs` makes every log record pass through it too.
"""

from __future__ import annotations

import base64
import logging
import re
from urllib.parse import parse_qsl, unquote, urlsplit

MASK = "***"
_MIN_SECRET_LENGTH = 3  # shorter values would mask ordinary words
_SECRETS: set[str] = set()

_URL_USERINFO = re.compile(r"(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*://)[^/?#@\s]+@")
_QUERY_VALUE = re.compile(r"(?P<name>[?&][^=&#\s/]+=)[^&#\s'\"<>]+")
_AUTHORIZATION = re.compile(r"\b(?P<name>Bearer|Basic)\s+[A-Za-z0-9._~+/=-]+", re.IGNORECASE)
_API_KEY = re.compile(r"\bsk-[A-Za-z0-9_-]{8,}")


def register_secret(value: str | None) -> None:
    """Mask `value` (also URL-encoded forms) in every later `redact`."""
    if value and len(value) >= _MIN_SECRET_LENGTH:
        _SECRETS.update({value, unquote(value)})


def register_url_secrets(url: str | None) -> None:
    """Mask the user, password and query values of `url`, and the Basic header a client makes of them."""
    if not url:
        return
    parts = urlsplit(url)
    if parts.username is not None or parts.password is not None:
        userinfo = parts.netloc.rpartition("@")[0]
        for value in (userinfo, parts.password, parts.username):
            register_secret(value)
        plain = f"{unquote(parts.username or '')}:{unquote(parts.password or '')}"
        register_secret(base64.b64encode(plain.encode("utf-8")).decode("ascii"))
    for _, value in parse_qsl(parts.query, keep_blank_values=False):
        register_secret(value)


def redact(text: str) -> str:
    """`text` with every registered secret and every credential-looking part masked."""
    for secret in sorted(_SECRETS, key=len, reverse=True):
        text = text.replace(secret, MASK)
    text = _URL_USERINFO.sub(rf"\g<scheme>{MASK}@", text)
    text = _QUERY_VALUE.sub(rf"\g<name>{MASK}", text)
    text = _AUTHORIZATION.sub(rf"\g<name> {MASK}", text)
    return _API_KEY.sub(f"sk-{MASK}", text)


def redact_logs() -> None:
    """Make every log record (ours, the OpenAI SDK's, httpx's) carry a redacted message; idempotent."""
    factory = logging.getLogRecordFactory()
    if getattr(factory, "redacts", False):
        return

    def redacting_factory(*args: object, **kwargs: object) -> logging.LogRecord:
        record = factory(*args, **kwargs)
        try:
            message = record.getMessage()
        except (TypeError, ValueError):  # a bad format string: logging reports it when it emits the record
            return record
        record.msg, record.args = redact(message), None
        return record

    redacting_factory.redacts = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(redacting_factory)
