"""The serving pipeline: sparse encoder in PyTorch, transformer and diffusion in ONNX Runtime.

A batch of B frames is one encoder call and one call per ONNX model.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence

import numpy as np
import torch

from ..model.batching import collate
from ..model.ddim import DDIMSchedule
from ..model.encoder import Sparse3DEncoder, require_tokens
from ..model.inference import BatchOutput, Stopwatch, batch_output, check_noise, prepare_checked
from ..model.preprocess import Cloud, make_preprocessor
from ..protocol.frames import RGBD
from . import ort_cache
from .bundle import DIFFUSION_FILES, ENCODER_FILE, GRAPH_REVISION, TRANSFORMER_FILE, Bundle, BundleError
from .cache import cache_root
from .runtime_options import RuntimeOptions

log = logging.getLogger(__name__)


def _session(bundle: Bundle, name: str, options: RuntimeOptions, spin: bool):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = options.resolved_threads()
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Two sessions and torch's pool share the cores: a pool that kept spinning after its run would
    # steal them from the next stage, so a spinning pool stops when its run returns.
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    so.add_session_config_entry("session.force_spinning_stop", "1")
    # a restart loads the graph ONNX Runtime optimised the first time (the same graph, much faster)
    cache = cache_root() / "ort-optimised"
    try:
        return ort_cache.session(bundle.path(name), so, options.ort_providers(), cache, bundle.file_sha256(name))
    except ort.capi.onnxruntime_pybind11_state.Fail as exc:
        # bundles exported before 2026-12-24 declare the onnx library's newest IR version (14 from onnx 1.23 on)
        found = re.search(r"Unsupported model IR version: (\d+), max supported IR version: (\d+)", str(exc))
        if found is None:
            raise
        raise BundleError(
            f"{bundle.root}: {name} declares ONNX IR version {found[1]}, onnxruntime {ort.__version__} reads up to "
            f"{found[2]}; export the checkpoint again with this rise-serve (it writes the lowest IR version the "
            "graphs need; for a cached bundle, remove that folder and start again), or install a newer onnxruntime"
        ) from exc


class OnnxPipeline:
    """Bundle-backed pipeline implementing `rise_serve.model.inference.Pipeline`."""

    def __init__(self, bundle: Bundle, options: RuntimeOptions | None = None):
        self.options = options or RuntimeOptions()
        self.bundle = bundle
        if bundle.graph_revision < GRAPH_REVISION:
            log.warning(
                "%s holds graphs of exporter revision %d (current: %d); they give the same actions but may run "
                "slower or need a newer onnxruntime: export the checkpoint again with rise-export",
                bundle.root,
                bundle.graph_revision,
                GRAPH_REVISION,
            )
        self.config = bundle.config
        self.processing = bundle.processing
        self.device = torch.device(self.options.device)
        torch.set_num_threads(self.options.resolved_encoder_threads())  # torch runs only the encoder here
        self.encoder = self._load_encoder()
        always = self.options.spin == "always"
        self.transformer = _session(bundle, TRANSFORMER_FILE, self.options, spin=always)
        self.design = bundle.diffusion_design
        diffusion_file = DIFFUSION_FILES[self.design]
        self.diffusion = _session(bundle, diffusion_file, self.options, spin=always)
        # Waking a sleeping worker for each of the sampler's ~7 500 operators costs a lone request
        # ~7 ms on 2 cores; a spinning worker avoids that but takes the core that the next frame's
        # preprocessing needs in a busy server. So a spinning twin (~120 MB) runs only the batches
        # the engine calls exclusive; how the workers wait is all it changes, not the actions.
        workers = self.options.resolved_threads() > 1  # one thread has no workers to wake
        alone = self.options.spin == "alone" and self.options.device == "cpu" and workers
        self.spinning_diffusion = _session(bundle, diffusion_file, self.options, spin=True) if alone else None
        self.schedule = DDIMSchedule.official(self.config.num_train_timesteps, self.config.num_inference_steps)
        self.preprocessor = make_preprocessor(
            self.options.preprocess, self.options.device, self.options.resolved_frame_threads()
        )

    def _load_encoder(self) -> Sparse3DEncoder:
        c = self.config
        encoder = Sparse3DEncoder(c.input_dim, c.obs_feature_dim, c.max_num_token, c.encoder_init_dim, c.encoder_planes)
        state = torch.load(self.bundle.path(ENCODER_FILE), map_location="cpu", weights_only=True)
        try:
            encoder.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise BundleError(
                f"{self.bundle.path(ENCODER_FILE)} does not fit the manifest's configuration: {exc}"
            ) from exc
        return encoder.eval().to(self.device)

    def prepare(self, frame: RGBD | np.ndarray) -> Cloud:
        return prepare_checked(frame, self.processing, self.preprocessor)

    def run(self, clouds: Sequence[Cloud], noise: np.ndarray, exclusive: bool = False) -> BatchOutput:
        noise = check_noise(noise, len(clouds), self.config)
        watch = Stopwatch()
        with watch.stage("encoder"), torch.inference_mode():
            sparse = collate(clouds, self.device)
            tokens = require_tokens(self.encoder(sparse, len(clouds), [c.coords for c in clouds]))
            # Padding slots are masked out of attention; dropping the all-padding tail saves
            # most of the transformer's work (a frame has ~10-60 of the 100 slots filled).
            used = int(tokens.num_tokens.max())
            token_np = tokens.tokens[:, :used].cpu().numpy()
            pos_np = tokens.pos[:, :used].cpu().numpy()
            mask_np = tokens.padding_mask[:, :used].cpu().numpy()
        with watch.stage("transformer"):
            readout = self.transformer.run(None, {"tokens": token_np, "pos": pos_np, "padding_mask": mask_np})[0]
        with watch.stage("diffusion"):
            normalized = self._sample(self.diffusion_session(exclusive), readout, noise)
        return batch_output(normalized, tokens.num_tokens, self.processing, watch.ms)

    @property
    def exclusive_differs(self) -> bool:
        return self.spinning_diffusion is not None

    # ONNX Runtime plans each new shape within the run (batch 3 first: 122 ms, then 137, 138; scratch)
    setup_per_batch_size = False

    def diffusion_session(self, exclusive: bool):
        """The session that runs the diffusion head: the spinning twin for an exclusive batch, if any."""
        return self.spinning_diffusion if exclusive and self.spinning_diffusion is not None else self.diffusion

    def _sample(self, session, readout: np.ndarray, noise: np.ndarray) -> np.ndarray:
        if self.design == "unrolled":
            return session.run(None, {"readout": readout, "noise": noise})[0]
        sample = torch.from_numpy(noise.copy())
        for index, t in enumerate(self.schedule.timesteps):
            feed = {"sample": sample.numpy(), "timestep": np.array([t], dtype=np.int64), "readout": readout}
            eps = torch.from_numpy(session.run(None, feed)[0])
            sample = self.schedule.step(index, sample, eps)
        return sample.numpy()
