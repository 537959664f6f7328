"""Request parsing and validation: everything a client sends becomes a value or a 4xx.

Nothing here moves anything; a request reaches the session only after these checks passed.
Every failure is a ``RequestError`` carrying a 4xx status and a message naming the field.
Bodies are bounded before parsing (size by the caller, nesting depth here), ids are bounded
ASCII digits, numbers are ints (not bools or floats) within the kit's ranges.
"""

from __future__ import annotations

import json
import re
from typing import Any

from deploy.core.kit import PEGS_MM

#: The FLS kit: 12 pegs (deploy.core.kit.PEGS_MM) and 6 blocks; ids are 0-based.
KIT_PEGS = len(PEGS_MM)
KIT_BLOCKS = 6
MAX_ID_DIGITS = 9  # job ids: 1..999999999, ASCII digits only
_DIGITS = re.compile(rf"[0-9]{{1,{MAX_ID_DIGITS}}}", re.ASCII)
_LENGTH = re.compile(r"[0-9]{1,12}", re.ASCII)


class RequestError(Exception):
    """A request the daemon will not act on; carries the HTTP status."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers or {}


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate field {k!r}")
        d[k] = v
    return d


def json_depth(text: str) -> int:
    """Deepest nesting of arrays/objects in ``text`` (brackets inside strings do not count).
    A linear scan, so a bomb is measured without recursing into it."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_body(raw: bytes, max_depth: int = 8) -> dict[str, Any]:
    """Parse a request body into a dict (empty body -> {}); RequestError(400) otherwise."""
    if not raw.strip():
        return {}
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise RequestError(400, f"malformed JSON body: not UTF-8 ({e.reason})") from e
    depth = json_depth(text)
    if depth > max_depth:
        raise RequestError(400, f"malformed JSON body: nested {depth} deep (limit {max_depth})")
    try:
        value = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)
    except (ValueError, RecursionError) as e:
        raise RequestError(400, f"malformed JSON body: {e}") from e
    if not isinstance(value, dict):
        raise RequestError(400, f"the body must be a JSON object, got {type(value).__name__}")
    return value


def content_length(values: list[str] | None, max_bytes: int) -> int:
    """The body length from the Content-Length header(s): plain ASCII digits, one value."""
    if not values:
        return 0
    distinct = {v.strip() for v in values}
    if len(distinct) != 1:
        raise RequestError(400, "bad Content-Length: conflicting values")
    text = distinct.pop()
    if not _LENGTH.fullmatch(text):
        raise RequestError(400, "bad Content-Length: not a non-negative integer")
    length = int(text)
    if length > max_bytes:
        raise RequestError(413, f"body over {max_bytes} bytes")
    return length


def job_id(text: str) -> int:
    """A job id from a path: 1 to ``MAX_ID_DIGITS`` ASCII digits, else 404."""
    if not _DIGITS.fullmatch(text):
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise RequestError(404, f"no job {shown!r} (ids are up to {MAX_ID_DIGITS} digits)")
    return int(text)


def _shown(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:60] + "..."


def int_field(body: dict, name: str, lo: int, hi: int, required: bool) -> int | None:
    if name not in body or body[name] is None:
        if required:
            raise RequestError(400, f"'{name}' is required")
        return None
    v = body[name]
    if isinstance(v, bool) or not isinstance(v, int):
        raise RequestError(400, f"'{name}' must be an integer, got {_shown(v)}")
    if not lo <= v <= hi:
        raise RequestError(422, f"'{name}' must be in {lo}..{hi}, got {_shown(v)}")
    return v


def bool_field(body: dict, name: str) -> bool:
    v = body.get(name, False)
    if not isinstance(v, bool):
        raise RequestError(400, f"'{name}' must be true or false, got {_shown(v)}")
    return v


def only(body: dict, allowed: set[str]) -> None:
    unknown = sorted(set(body) - allowed)
    if unknown:
        shown = [k if len(k) <= 40 else k[:40] + "..." for k in unknown[:5]]
        raise RequestError(400, f"unknown field(s) {shown}; allowed: {sorted(allowed)}")


def validate_trial(body: dict, max_seed: int) -> dict[str, Any]:
    only(body, {"seed", "wait"})
    return {"seed": int_field(body, "seed", 0, max_seed, required=True)}


#: What ``POST /subtask`` may ask: a pick, a place, or a release (open the jaws where the tool
#: is: the operator's answer when the session does not know what they hold).
SUBTASK_KINDS = ("pick", "place", "release")


def validate_subtask(body: dict) -> dict[str, Any]:
    """``{"kind", "peg"?, "block"?}`` with ids checked against the kit (12 pegs, 6 blocks);
    ``{"kind": "release"}`` takes neither."""
    only(body, {"kind", "peg", "block", "wait"})
    kind = body.get("kind")
    if kind not in SUBTASK_KINDS:
        raise RequestError(
            400, f'\'kind\' must be "pick", "place" or "release", got {_shown(kind)}'
        )
    if kind == "release":
        given = sorted(k for k in ("peg", "block") if k in body)
        if given:
            raise RequestError(400, f"release takes no 'peg' or 'block' (got {given})")
        return {"kind": kind, "peg": None, "block": None}
    peg = int_field(body, "peg", 0, KIT_PEGS - 1, required=kind == "place")
    block = int_field(body, "block", 0, KIT_BLOCKS - 1, required=False)
    if kind == "pick" and peg is None and block is None:
        raise RequestError(400, "a pick needs 'block' or 'peg' (the peg the block sits on)")
    return {"kind": kind, "peg": peg, "block": block}
