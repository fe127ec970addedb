"""Keep secrets out of logs: API keys, Bearer headers and presigned URLs' signatures.

:func:`install` puts a log-record factory in front of the process's one, so that every record
of every logger (uvicorn's access log, Celery's, ours) is redacted when it is made, whatever
handlers the process configures later. An API key keeps its public prefix (``pq_`` + 8
characters, the same one the key listing shows), so a log line still says which key it was.
"""

from __future__ import annotations

import logging
import re
import threading
from typing import Any

MARK = "[redacted]"

_PATTERNS: tuple[tuple[re.Pattern[str], str], ...] = (
    # Pirqa API keys: pq_ + 43 url-safe characters; keep the listing prefix
    (re.compile(r"\b(pq_[A-Za-z0-9_-]{8})[A-Za-z0-9_-]{8,}"), r"\1" + MARK),
    # Authorization headers, whatever the token
    (re.compile(r"(?i)\b(authorization[\"']?\s*[:=]\s*[\"']?(?:bearer|basic|aws4-hmac-sha256)\s+)"
                r"[^\s\"',]+"), r"\1" + MARK),
    (re.compile(r"(?i)\b(bearer\s+)[A-Za-z0-9._~+/=-]{16,}"), r"\1" + MARK),
    # presigned URLs: S3 signatures and credentials, the local store's HMAC
    (re.compile(r"(?i)([?&](?:x-amz-signature|x-amz-credential|x-amz-security-token|signature"
                r"|awsaccesskeyid|sig)=)[^&\s\"'#]+"), r"\1" + MARK),
)

_lock = threading.Lock()
_installed = False


def redact(text: str) -> str:
    """Return ``text`` with keys, Bearer tokens and URL signatures replaced by a mark."""
    for pattern, repl in _PATTERNS:
        text = pattern.sub(repl, text)
    return text


def _redact_arg(value: Any) -> Any:
    return redact(value) if isinstance(value, str) else value


def redact_record(record: logging.LogRecord) -> logging.LogRecord:
    """Redact a record in place: its message, its arguments one by one (formatters such as
    uvicorn's access log read ``record.args`` themselves, so their shape is kept) and the
    text of its traceback."""
    try:
        message = record.getMessage()
    except Exception:  # noqa: BLE001 - a broken format string is logging's problem, not ours
        return record
    if record.exc_info and not record.exc_text:
        # formatters print exc_text when it is set: the traceback's text, redacted
        record.exc_text = redact(logging.Formatter().formatException(record.exc_info))
    if record.stack_info:
        record.stack_info = redact(record.stack_info)
    clean = redact(message)
    if clean == message:
        return record
    args: Any
    if isinstance(record.args, tuple):
        args = tuple(_redact_arg(a) for a in record.args)
    elif isinstance(record.args, dict):
        args = {k: _redact_arg(v) for k, v in record.args.items()}
    else:
        args = record.args
    record.msg, record.args = _redact_arg(record.msg), args
    try:
        if record.getMessage() == clean:
            return record
    except Exception:  # noqa: BLE001 - fall back to the formatted, redacted message
        pass
    # a secret the arguments did not carry as text (an object's str): keep the message only
    record.msg, record.args = clean, ()
    return record


class RedactingFilter(logging.Filter):
    """A filter for handlers that do not go through :func:`install`'s factory."""

    def filter(self, record: logging.LogRecord) -> bool:
        redact_record(record)
        return True


def install() -> None:
    """Redact every log record this process makes from now on (idempotent)."""
    global _installed
    with _lock:
        if _installed:
            return
        previous = logging.getLogRecordFactory()

        def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
            return redact_record(previous(*args, **kwargs))

        logging.setLogRecordFactory(factory)
        _installed = True
