"""HTTP byte transport: POST /v1/infer and GET /v1/metadata on one keep-alive connection pool."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from ..request_body import RequestBody
from ..wire import CONTENT_TYPE, DEADLINE_HEADER, NO_DEADLINE, REQUEST_ID_HEADER, ROBOT_ID_HEADER
from .base import RequestHints, TransportError

if TYPE_CHECKING:
    import httpx


class HttpTransport:
    """Thread-safe (httpx.Client is). The token travels as `Authorization: Bearer <token>`."""

    def __init__(self, url: str, token: str | None = None):
        import httpx

        headers = {"content-type": CONTENT_TYPE, "accept": CONTENT_TYPE}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self.url = url.rstrip("/")
        self._client: httpx.Client = httpx.Client(base_url=self.url, headers=headers)

    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        return self._call("POST", "/v1/infer", payload, timeout, _hint_headers(hints))

    def infer_body(self, body: RequestBody, timeout: float, hints: RequestHints | None = None) -> bytes:
        """Sends the body in 256 KiB pieces copied as the socket takes them: the server reads the
        first while the rest is copied (0.25-0.5 ms less per 4.4 MB frame than joining it first in
        scratch runs and one A/B here; within HTTP's run-to-run noise in another, docs/benchmarks.md)."""
        return self._call("POST", "/v1/infer", body, timeout, _hint_headers(hints))

    def metadata(self, timeout: float) -> bytes:
        return self._call("GET", "/v1/metadata", None, timeout)

    def _call(
        self,
        method: str,
        path: str,
        payload: bytes | RequestBody | None,
        timeout: float,
        headers: dict[str, str] | None = None,
    ) -> bytes:
        import httpx

        content: Iterator[bytes] | None = None
        if isinstance(payload, RequestBody):  # declared length: one plainly framed body, not chunked
            content = payload.chunks()
            headers = {**(headers or {}), "content-length": str(payload.size)}
        elif payload is not None:
            # httpx's response and its stream refer to each other, so a response, and the request
            # body it keeps, lives until the next garbage collection: one 4.4 MB frame per request,
            # and each next one faulted into fresh pages (553 page faults per request against 48,
            # docs/benchmarks.md). A one-item iterator lets the body go once it is sent; the
            # declared length keeps it one plainly framed body rather than a chunked one.
            content = iter((payload,))
            headers = {**(headers or {}), "content-length": str(len(payload))}
        try:
            response = self._client.request(method, path, content=content, headers=headers, timeout=timeout)
        except httpx.HTTPError as exc:
            raise TransportError(f"{self.url}{path}: {type(exc).__name__}: {exc}") from exc
        if response.headers.get("content-type", "").split(";")[0] != CONTENT_TYPE:
            raise TransportError(f"{self.url}{path}: HTTP {response.status_code} without a msgpack body")
        return response.content

    def close(self) -> None:
        self._client.close()


def _hint_headers(hints: RequestHints | None) -> dict[str, str] | None:
    if hints is None:
        return None
    # repr: the shortest decimal that reads back as the same float; "none": the body has no deadline_ms
    deadline = NO_DEADLINE if hints.deadline_ms is None else repr(float(hints.deadline_ms))
    return {REQUEST_ID_HEADER: hints.request_id, ROBOT_ID_HEADER: hints.robot_id, DEADLINE_HEADER: deadline}
