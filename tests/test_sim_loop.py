"""The closed loop through the real product path: sim frames -> RiseClient -> rise-serve -> sim arm."""

from __future__ import annotations

import numpy as np
import pytest

from rise_serve.client.config import ClientConfig
from rise_serve.client.policy_client import PolicyClient
from rise_serve.client.sim.demo import DemoConfig, demo_calibration, run_cell
from rise_serve.client.sim.server_process import ServeProcess
from rise_serve.protocol.transport import HttpTransport


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """rise-serve with no --ckpt: the built-in demo model trained on rise-sim demonstrations."""
    folder = tmp_path_factory.mktemp("loop")
    with ServeProcess(None, folder / "server.log") as server:
        yield server, folder


def test_the_default_model_is_the_trained_demo(served):
    server, _ = served
    client = PolicyClient(HttpTransport(server.url), "probe", timeout=30)
    meta = client.metadata()
    client.close()
    assert meta.model_name == "rise-demo" and meta.untrained is False
    assert meta.training["trained_by"] == "rise-train" and meta.training["dataset"]["scenes"] >= 50
    assert meta.processing["workspace_max"][1] == 0.155, "the crop comes from the shipped rise-config.json"


def test_an_episode_closes_the_loop(served):
    server, folder = served
    config = DemoConfig(workdir=folder, episodes=1)
    calibration = demo_calibration(config, None)
    (episode,) = run_cell(server, config, calibration, "rise-act", 0.0, "zenoh", 1).episodes
    assert episode.round_trip_ms is not None, "chunks came back from the server"
    assert episode.ticks - episode.holds >= 10, "the arm was commanded"
    # the policy's chunks moved the arm (how well it does the task is rise-demo's table, not a pass/fail test)
    assert np.linalg.norm(episode.path - episode.path[0], axis=1).max() > 0.03
    safety = ClientConfig().safety  # every commanded pose went through the safety filter's box
    assert (episode.path >= np.asarray(safety.workspace_min) - 1e-6).all()
    assert (episode.path <= np.asarray(safety.workspace_max) + 1e-6).all()


def test_injected_latency_shows_in_the_round_trip(served):
    server, folder = served
    config = DemoConfig(workdir=folder, episodes=1, sim=DemoConfig().sim)
    calibration = demo_calibration(config, None)
    (episode,) = run_cell(server, config, calibration, "new", 300.0, "http", 1).episodes
    assert episode.round_trip_ms is not None and episode.round_trip_ms >= 600.0
