"""The access token of an HTTP `Authorization` header, read the same way by every front-end."""

from __future__ import annotations


def header_token(header: str | None, schemes: tuple[str, ...] = ("bearer",)) -> str | None:
    """`<scheme> <token>` -> the token; None without a header; "" (never authorized) for another scheme.

    Schemes compare case-insensitively (RFC 9110), so "bearer", "Bearer" and "BEARER" are one.
    """
    if header is None:
        return None
    scheme, _, value = header.strip().partition(" ")
    return value.strip() if scheme.lower() in schemes else ""
