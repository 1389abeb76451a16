"""One reading of the Authorization header for the HTTP API, /debug and the openpi WebSocket."""

from __future__ import annotations

import pytest

from rise_serve.server.authorization import header_token


@pytest.mark.parametrize(
    ("header", "schemes", "token"),
    [
        (None, ("bearer",), None),  # no header: no token, so 'missing' rather than 'wrong'
        ("Bearer s3cret", ("bearer",), "s3cret"),
        ("bearer s3cret ", ("bearer",), "s3cret"),  # schemes are case-insensitive (RFC 9110)
        ("BEARER  s3cret", ("bearer",), "s3cret"),
        ("Bearer", ("bearer",), ""),  # a scheme without a token is a wrong token, never a match
        ("Basic dXNlcjpwYXNz", ("bearer",), ""),
        ("Api-Key s3cret", ("bearer",), ""),
        ("Api-Key s3cret", ("api-key", "bearer"), "s3cret"),  # openpi's client
    ],
)
def test_the_token_of_an_authorization_header(header, schemes, token):
    assert header_token(header, schemes) == token
