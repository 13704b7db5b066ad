"""Keeping API keys out of logs, exceptions and reprs.

`Secret` holds a value that only `reveal()` returns; str/repr/format show `***`. Every revealed value is
registered, and `redact()` removes registered values (and any `key=`/`signature=` URL parameter) from
text. `install_redaction()` applies that to every log record as it is created, whichever logger or
handler sees it (urllib3 logs request URLs with their query strings at DEBUG level).
"""

from __future__ import annotations

import hmac
import logging
import re
import threading

MASK = "***"
_URL_SECRET = re.compile(r"(?i)\b(key|signature|client_secret|api_key)=[^&\s'\"]+")
_known: set[str] = set()
_lock = threading.Lock()
_installed = False


class Secret:
    """A secret string: `reveal()` gives the value; printing, repr and f-strings give `***`."""

    __slots__ = ("_value",)

    def __init__(self, value: str) -> None:
        if not isinstance(value, str) or not value:
            raise ValueError("a Secret needs a non-empty string")
        self._value = value
        register(value)

    def reveal(self) -> str:
        """The raw value, for the one place that must send it (an HTTP parameter)."""
        return self._value

    def __repr__(self) -> str:
        return f"Secret('{MASK}')"

    def __str__(self) -> str:
        return MASK

    def __format__(self, spec: str) -> str:
        return MASK

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Secret) and hmac.compare_digest(self._value, other._value)

    def __hash__(self) -> int:
        return hash(Secret)

    def __reduce__(self):
        raise TypeError("a Secret cannot be serialised")


def register(value: str) -> None:
    """Remember a secret value so `redact` removes it from any text."""
    if value:
        with _lock:
            _known.add(value)


def redact(text: str) -> str:
    """`text` with every registered secret and every key=/signature= URL parameter replaced by ***."""
    out = _URL_SECRET.sub(lambda m: f"{m.group(1)}={MASK}", str(text))
    for value in sorted(_known, key=len, reverse=True):
        out = out.replace(value, MASK)
    return out


class RedactingFilter(logging.Filter):
    """A logging filter that rewrites a record's message and traceback without secrets (never drops it)."""

    def filter(self, record: logging.LogRecord) -> bool:
        redact_record(record)
        return True


def redact_record(record: logging.LogRecord) -> logging.LogRecord:
    """Format the message (and exception text) of `record` now, redacted, so no handler sees the raw args."""
    try:
        message = record.getMessage()
    except (TypeError, ValueError):  # a malformed %-format: keep the parts, redacted
        message = f"{record.msg} {record.args}"
    record.msg = redact(message)
    record.args = None
    if record.exc_info and not record.exc_text:
        record.exc_text = logging.Formatter().formatException(record.exc_info)
    if record.exc_text:
        record.exc_text = redact(record.exc_text)
    if record.stack_info:
        record.stack_info = redact(record.stack_info)
    return record


def install_redaction() -> None:
    """Redact every log record at creation (a record factory), so all loggers and handlers are covered."""
    global _installed
    with _lock:
        if _installed:
            return
        previous = logging.getLogRecordFactory()

        def factory(*args, **kwargs) -> logging.LogRecord:
            return redact_record(previous(*args, **kwargs))

        logging.setLogRecordFactory(factory)
        _installed = True
