"""The robot-side half of rise-serve: numpy, msgpack, zenoh and httpx only (no torch)."""
