"""Reading request headers: one way, for the cache-hit path and the routes alike.

A header that appears on several lines is one list for RFC 9110 (section 5.3: the lines
join with commas), except for the fields whose value is a single item. Those are refused
when repeated (400) before anything reads them, so no layer can key on one copy while
another answers from the other (docs/API.md "Headers"). The media-type rules (Accept with
q-values, Content-Type with its charset, Content-Encoding, If-None-Match with weak
comparison) live here too, each in one function.
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable

from .errors import GLB, JSON, ServiceError

# Fields with one value each (RFC 9110: not list-valued); a second line is a 400.
SINGLE = (b"content-type", b"content-length", b"content-encoding", b"x-api-key", b"host")
# What the service answers, in its order of preference among equally acceptable types.
OFFERS = (JSON, GLB)

Headers = Iterable[tuple[bytes, bytes]]


def collect(headers: Headers) -> dict[bytes, str]:
    """Every field's value in one pass: lines of a list field joined with ', ' (RFC 9110
    5.3); ServiceError 400 if a single-valued field (``SINGLE``) appears twice."""
    out: dict[bytes, str] = {}
    for name, raw in headers:
        text = raw.decode("latin-1")
        if name not in out:
            out[name] = text
        elif name in SINGLE:
            raise ServiceError(400, "Repeated header", f"{name.decode()} may appear once, got several")
        else:
            out[name] = f"{out[name]}, {text}"
    return out


def value(headers: Headers, name: bytes) -> str | None:
    """One field's value, read as ``collect`` reads it; None if absent."""
    return collect(headers).get(name)


def _q(params: list[str], accept: str) -> float:
    for p in params:
        k, _, v = p.partition("=")
        if k.strip().lower() == "q":
            try:
                q = float(v.strip())
            except ValueError:
                q = -1.0
            if not 0.0 <= q <= 1.0:
                raise ServiceError(
                    400, "Bad Accept header", f"q must be a number in [0, 1], got {v.strip()!r} in {accept!r}"
                )
            return q
    return 1.0


def negotiate(accept: str | None) -> str:
    """The media type to answer, by RFC 9110 12.5.1: each offer takes the q of the most
    specific range that matches it; q=0 is "not acceptable"; the highest q wins, then the
    more specific match (``model/gltf-binary, */*`` asks for GLB), then JSON. 406 if none."""
    if accept is None or accept.strip() in ("", "*/*"):
        return JSON
    ranges: list[tuple[str, str, float]] = []
    for part in accept.split(","):
        if not part.strip():
            continue
        kind, *params = part.split(";")
        main, _, sub = kind.strip().lower().partition("/")
        ranges.append((main, sub, _q(params, accept)))
    best: tuple[float, int, int] | None = None
    chosen = None
    for rank, offer in enumerate(OFFERS):
        o_main, o_sub = offer.split("/")
        match: tuple[int, float] | None = None  # (specificity, q) of the most specific range
        for main, sub, q in ranges:
            if (main, sub) == (o_main, o_sub):
                spec = 2
            elif main == o_main and sub == "*":
                spec = 1
            elif (main, sub) == ("*", "*"):
                spec = 0
            else:
                continue
            if match is None or spec > match[0]:
                match = (spec, q)
        if match is None or match[1] == 0.0:
            continue
        score = (match[1], match[0], -rank)
        if best is None or score > best:
            best, chosen = score, offer
    if chosen is None:
        raise ServiceError(
            406,
            "Not acceptable",
            f"this server answers {JSON} or {GLB}; Accept was {accept!r}",
            {"Vary": "Accept"},
        )
    return chosen


FORMATS = {"json": JSON, "glb": GLB}


def choose(fmt: str | None, accept: str | None) -> str:
    """``format=`` wins over Accept (406 for anything but json or glb)."""
    if fmt is None:
        return negotiate(accept)
    if fmt not in FORMATS:
        raise ServiceError(
            406, "Not acceptable", f"format must be 'json' or 'glb', got {fmt!r}", {"Vary": "Accept"}
        )
    return FORMATS[fmt]


def check_body_coding(content_type: str | None, content_encoding: str | None) -> None:
    """A body this server can read: JSON, UTF-8, not compressed; else 415 naming what came."""
    if content_encoding is not None and content_encoding.strip().lower() not in ("", "identity"):
        raise ServiceError(
            415,
            "Unsupported media type",
            f"Content-Encoding {content_encoding!r} is not decoded here; send the body uncompressed",
        )
    kind, *params = (content_type or "").split(";")
    kind = kind.strip().lower()
    if kind != JSON:
        raise ServiceError(
            415, "Unsupported media type", f"expected Content-Type {JSON}, got {kind or 'none'!r}"
        )
    for p in params:
        k, _, v = p.partition("=")
        if k.strip().lower() == "charset" and v.strip().strip('"').lower() not in ("utf-8", "utf8"):
            raise ServiceError(
                415, "Unsupported media type", f"expected the body in UTF-8, got charset {v.strip()!r}"
            )


def etag_matches(if_none_match: str | None, etag: str) -> bool:
    """If-None-Match by RFC 9110 13.1.2: ``*`` or a list of entity tags, compared weakly
    (``W/"x"`` matches ``"x"``)."""
    if if_none_match is None:
        return False
    if if_none_match.strip() == "*":
        return True
    want = etag.removeprefix("W/")
    return any(tag.strip().removeprefix("W/") == want for tag in if_none_match.split(","))


def key_ok(expected: str | None, got: str | None) -> bool:
    """The one API-key check (constant time), for the cache-hit path and the routes."""
    if expected is None:
        return True
    return hmac.compare_digest((got or "").encode(), expected.encode())
