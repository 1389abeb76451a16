"""Rendezvous (highest-random-weight) hashing: which replica serves which robot.

Each client ranks the live replicas for a robot by a hash of (replica, robot) and sends to
the first. Clients agree without talking to each other, robots spread evenly, and when a
replica joins or leaves only the robots whose first choice it is (or becomes) move; the
others keep their replica, and with it any warm state on that machine.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable


def weight(replica_id: str, key: str) -> int:
    """A 64-bit score of `key` on `replica_id`, the same in every process and on every machine.

    blake2b rather than hash(): Python salts str hashes per process, and every client must
    compute the same ranking.
    """
    digest = hashlib.blake2b(f"{replica_id}\x00{key}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def rank(key: str, replica_ids: Iterable[str]) -> list[str]:
    """`replica_ids` from most to least preferred for `key` (duplicates dropped)."""
    # the id breaks ties, so the order is total even in the (astronomically unlikely) case of equal weights
    return sorted(set(replica_ids), key=lambda replica: (weight(replica, key), replica), reverse=True)
