"""The shared kernel of rise-serve: what the robot client and the server both stand on.

`wire` (messages and their msgpack codec), `frames` (RGBD, Intrinsics), `images` (payload
encodings), `keys` (the Zenoh key schema), `defaults` (local addresses, the demo model's
name), `zenoh_config` (session configuration), `options` and `arguments` (config dataclass
fields and the command lines generated from them), `transport` (the HTTP and Zenoh byte
transports, so tools other than the robot client can reach a server) and `recordings`
(recorded-frame folders: reading, writing, RealSense capture, rise-record).

It imports neither the client nor the server, nor torch, onnxruntime or open3d (see the
import contracts in pyproject.toml and docs/architecture.md).
"""
