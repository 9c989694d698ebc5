"""Key expressions: the canonical subset of Zenoh's rules both bus implementations accept."""

from __future__ import annotations

from functools import lru_cache

from common.errors import BusError

_FORBIDDEN_KEY_CHARS = set("#?$")


@lru_cache(maxsize=1024)
def _chunks(key: str, wildcards: bool) -> tuple[str, ...]:
    if not isinstance(key, str) or not key:
        raise BusError(f"key expression {key!r} must be a non-empty string")
    if key.startswith("/") or key.endswith("/") or "//" in key:
        raise BusError(f"key expression {key!r}: no leading/trailing '/' and no empty chunk '//'")
    bad = _FORBIDDEN_KEY_CHARS.intersection(key)
    if bad:
        raise BusError(f"key expression {key!r}: characters {''.join(sorted(bad))!r} are not allowed")
    chunks = tuple(key.split("/"))
    for i, c in enumerate(chunks):
        if "*" in c:
            if c not in ("*", "**"):
                raise BusError(f"key expression {key!r}: '*' must be a whole chunk ('*' or '**')")
            if not wildcards:
                raise BusError(f"key expression {key!r}: wildcards are not allowed here")
            if c == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
                raise BusError(f"key expression {key!r} is not canonical ('**/*' -> '*/**', '**/**' -> '**')")
    return chunks


def check_key(key: str, *, wildcards: bool = True) -> str:
    """Return ``key`` if it is a canonical key expression of the supported subset, else BusError."""
    _chunks(key, wildcards)
    return key


def key_intersects(a: str, b: str) -> bool:
    """Whether some concrete key matches both key expressions (Zenoh's ``KeyExpr.intersects``).

    ``*`` matches one chunk, ``**`` zero or more; neither matches a verbatim chunk (starting ``@``).
    """
    return _intersects(_chunks(a, True), _chunks(b, True))


@lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return all(c == "**" for c in b)
    if not b:
        return all(c == "**" for c in a)
    x, y = a[0], b[0]
    if x == "**":
        # ** matches nothing more, or swallows b's first chunk (unless verbatim) and stays
        return _intersects(a[1:], b) or (not y.startswith("@") and _intersects(a, b[1:]))
    if y == "**":
        return _intersects(a, b[1:]) or (not x.startswith("@") and _intersects(a[1:], b))
    if x == y or (x == "*" and not y.startswith("@")) or (y == "*" and not x.startswith("@")):
        return _intersects(a[1:], b[1:])
    return False
