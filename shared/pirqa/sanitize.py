"""One input sanitiser for text and JSON numbers, used wherever input enters (API, CLI).

PostgreSQL text cannot hold NUL (a NUL in an id or a name was a 500 with the connection
reset), and JSON's ``NaN``/``Infinity`` (which Python's parser accepts) are no number any
column or job can use. Control characters, bidirectional overrides and ANSI escapes in names
make log lines and listings lie about what they show. So before anything reaches the
database, every string is checked by :func:`text_problem` and every JSON document by
:func:`json_problem`; each answers ``None`` or one sentence naming the place and the fault.
"""

from __future__ import annotations

import math
import re
import unicodedata
from typing import Any

# C0 and C1 controls except tab, line feed and carriage return (ANSI escapes start with ESC),
# bidirectional embeddings/overrides/isolates, and the line/paragraph separators
_UNSAFE = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069"
                     "\u2028\u2029\ufeff]")
_NAMES = {"\x00": "a NUL character (\\u0000)", "\x1b": "an escape character (\\u001b)"}


def _describe(char: str) -> str:
    if char in _NAMES:
        return _NAMES[char]
    code = f"\\u{ord(char):04x}"
    name = unicodedata.name(char, "")
    return f"the control character {code}" + (f" ({name.lower()})" if name else "")


def text_problem(value: str, *, where: str) -> str | None:
    """Why ``value`` (found at ``where``) is refused, or None when it is clean."""
    found = _UNSAFE.search(value)
    if found is None:
        return None
    return (f"{where}: contains {_describe(found.group())} at position {found.start()}; "
            "remove control characters and send it again")


def clean_name(value: str, *, field: str) -> str:
    """A name without its surrounding blanks; a name of blanks only is refused (``" "`` was
    stored as ``""``). Raises :class:`pirqa.errors.PirqaInputError`."""
    from pirqa.errors import PirqaInputError

    name = value.strip()
    if not name:
        raise PirqaInputError("must not be empty or blank; give a name people can read",
                              source=field)
    problem = text_problem(name, where=field)
    if problem:
        raise PirqaInputError(problem, source=field)
    return name


def json_problem(document: Any, *, where: str = "body") -> str | None:
    """The first unsafe string (key or value) or non-finite number in a parsed JSON document
    (``json.loads`` reads ``NaN``, ``Infinity`` and ``1e999`` as floats), or None."""
    stack: list[tuple[str, Any]] = [(where, document)]
    while stack:
        place, value = stack.pop()
        if isinstance(value, str):
            problem = text_problem(value, where=place)
            if problem:
                return problem
        elif isinstance(value, dict):
            for key, item in value.items():
                problem = text_problem(key, where=f"{place} (a key)")
                if problem:
                    return problem
                stack.append((f"{place}.{key}" if place else key, item))
        elif isinstance(value, list):
            stack.extend((f"{place}[{i}]", item) for i, item in enumerate(value))
        elif isinstance(value, float) and not math.isfinite(value):
            return f"{place}: {value} is not a finite number; send finite numbers only"
    return None
