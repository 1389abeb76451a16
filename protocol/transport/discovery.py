"""Which rise-serve models answer on a Zenoh network: one query on `rise/*/metadata`.

Every server with a default prefix (rise/<model-name>) answers there. rise-load uses it to
find the one model to load-test; a transport whose prefix got no answer uses it to say which
prefixes do answer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..keys import DISCOVERY_KEY, prefix_of_metadata_key
from ..wire import ErrorCode, ProtocolError, decode_metadata


@dataclass(frozen=True)
class Discovery:
    prefixes: tuple[str, ...]  # sorted
    refusals: tuple[str, ...]  # what servers that refused the token said


def discover(session: Any, token: bytes | None, timeout: float) -> Discovery:
    """Ask every server once; zenoh's own error replies (timeouts) are not reported."""
    import zenoh

    prefixes, refusals = set(), []
    for reply in session.get(DISCOVERY_KEY, attachment=token, target=zenoh.QueryTarget.ALL, timeout=timeout):
        if reply.ok is not None:
            prefixes.add(prefix_of_metadata_key(str(reply.ok.key_expr)))
            continue
        try:
            decode_metadata(reply.err.payload.to_bytes())
        except ProtocolError as exc:
            if exc.code is ErrorCode.UNAUTHORIZED:
                refusals.append(exc.message)
    return Discovery(tuple(sorted(prefixes)), tuple(refusals))


def wrong_prefix_hint(found: Discovery, asked: str) -> str:
    """What to tell a client whose prefix `asked` got no answer."""
    if found.prefixes:
        return (
            f"rise-serve answers here under {', '.join(found.prefixes)}, not {asked}: a server's key prefix is "
            "rise/<checkpoint name> (or its --key-prefix); set the client's key_prefix to one of these"
        )
    if found.refusals:
        return f"a rise-serve answered {DISCOVERY_KEY} but refused the token ({found.refusals[0]})"
    return (
        f"no rise-serve answers {DISCOVERY_KEY} either: check that it runs and that this client reaches it: "
        "its --zenoh-listen address (127.0.0.1 unless told otherwise), or in a fleet the router its "
        "--zenoh-connect names"
    )
