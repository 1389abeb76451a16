"""The Zenoh key schema as docs/protocol.md and docs/deploy.md spell it, from its one definition."""

from __future__ import annotations

from rise_serve.protocol import keys


def test_keys_are_the_documented_ones():
    prefix = keys.default_prefix("policy_last")
    assert prefix == "rise/policy_last"
    assert keys.infer_key(prefix) == "rise/policy_last/infer"
    assert keys.metadata_key(prefix) == "rise/policy_last/metadata"
    replica = keys.replica_prefix(prefix, "a1b2")
    assert keys.infer_key(replica) == "rise/policy_last/replica/a1b2/infer"
    assert keys.alive_key(prefix, "a1b2") == "rise/policy_last/alive/a1b2"
    assert keys.alive_pattern(prefix) == "rise/policy_last/alive/*"
    assert keys.DISCOVERY_KEY == "rise/*/metadata"


def test_replica_ids_and_prefixes_read_back_from_keys():
    assert keys.replica_of_alive_key("rise/m", "rise/m/alive/a1b2") == "a1b2"
    for other in ("rise/m/alive/", "rise/m/alive/a/b", "rise/mm/alive/a1b2", "rise/m/infer"):
        assert keys.replica_of_alive_key("rise/m", other) is None, other
    assert keys.prefix_of_metadata_key("rise/policy_last/metadata") == "rise/policy_last"
