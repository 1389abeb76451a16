"""How many torch operations each stage of the CUDA path dispatches for one frame, counted on the CPU.

    python bench/cuda_ops.py

On a GPU each operation that is not a view is at least one kernel launch, and at batch 1 the
launches, not the arithmetic, set the time; so the count is a proxy that a CPU can measure.
Counted with a TorchDispatchMode on the golden frame with the golden weights, as the PyTorch
pipeline runs on CUDA: fast preprocessing, collate + sparse encoder with the `dense` strategy
and no compiled kernels, the transformer on 100 padded tokens, and the sampler both ways in the
same run (`FilmTableSampler`, what the pipeline runs, against the model's own `DDIMSampler`).
Operations that make the host wait for the GPU (a result's shape or value read back: nonzero,
unique, bincount, repeat_interleave without output_size, item) are counted apart, with the
copies back to the host (`.tolist()`, `.cpu()`), which on the CPU dispatch nothing and are
counted as calls; boolean-mask indexing, which waits too, is not told apart from integer
indexing by its name and is not among them. Copies to the device wait as well (torch copies
pageable memory and then synchronises the stream); they are counted in a column of their own,
as calls that would copy on CUDA: `.to()` with a device, `torch.tensor` / `torch.as_tensor` with
a device, `new_tensor`, and indexing with a Python list (torch makes the index on the host).
"""

from __future__ import annotations

import collections
from contextlib import ExitStack
from pathlib import Path
from unittest import mock

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from common import cpu_flags, default_frames, golden_checkpoint
from rise_serve.export.graphs import SamplerGraph, TransformerGraph
from rise_serve.model.batching import collate
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.sparse import conv, kernel_map, sparse_kernel
from rise_serve.protocol.recordings.reader import RecordedFrames

VIEWS = {"alias", "as_strided", "chunk", "detach", "expand", "permute", "reshape", "select", "slice", "split",
         "split_with_sizes", "squeeze", "t", "transpose", "unbind", "unsqueeze", "view", "_unsafe_view"}  # fmt: skip
MAY_WAIT = {"nonzero", "unique_dim", "_unique2", "unique_consecutive", "masked_select", "item", "_local_scalar_dense",
            "bincount", "repeat_interleave (waits)"}  # fmt: skip
HOST_COPIES = ("tolist", "cpu")  # Tensor methods that copy to the host: a wait on CUDA


def _names_device(args: tuple, kwargs: dict) -> bool:
    return "device" in kwargs or any(isinstance(a, (torch.device, str)) for a in args)


def _lists_in(index: object) -> bool:
    return isinstance(index, list) or (isinstance(index, tuple) and any(isinstance(i, list) for i in index))


# Calls that copy host data to the device on CUDA, and which of their calls do: (owner, name, test).
UPLOADS = (
    (torch.Tensor, "to", lambda args, kwargs: _names_device(args[1:], kwargs)),
    (torch.Tensor, "new_tensor", lambda args, kwargs: True),
    (torch.Tensor, "__getitem__", lambda args, kwargs: _lists_in(args[1])),
    (torch.Tensor, "__setitem__", lambda args, kwargs: _lists_in(args[1])),
    (torch, "tensor", lambda args, kwargs: "device" in kwargs),
    (torch, "as_tensor", lambda args, kwargs: "device" in kwargs),
)


class Count(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.ops: collections.Counter[str] = collections.Counter()
        self.host_copies = 0  # not torch ops on the CPU: counted apart, as waits
        self.uploads = 0  # copies to the device on CUDA (each waits too)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        waits = name == "repeat_interleave" and (kwargs or {}).get("output_size") is None and len(args) < 3
        self.ops["repeat_interleave (waits)" if waits else name] += 1
        return func(*args, **(kwargs or {}))

    def __enter__(self):
        self._patches = ExitStack()
        for method in HOST_COPIES:
            self._patches.enter_context(mock.patch.object(torch.Tensor, method, self._host_copy(method)))
        for owner, name, copies in UPLOADS:
            self._patches.enter_context(mock.patch.object(owner, name, self._upload(getattr(owner, name), copies)))
        return super().__enter__()

    def __exit__(self, *exc):
        self._patches.close()
        return super().__exit__(*exc)

    def _host_copy(self, method: str):
        original = getattr(torch.Tensor, method)

        def copy(tensor, *args, **kwargs):
            self.host_copies += 1
            return original(tensor, *args, **kwargs)

        return copy

    def _upload(self, original, copies):
        def call(*args, **kwargs):
            self.uploads += bool(copies(args, kwargs))
            return original(*args, **kwargs)

        return call

    def row(self, stage: str) -> str:
        launches = sum(n for name, n in self.ops.items() if name not in VIEWS)
        waits = sum(n for name, n in self.ops.items() if name in MAY_WAIT) + self.host_copies
        return f"| {stage} | {sum(self.ops.values())} | {launches} | {waits} | {self.uploads} |"


def counted(fn, *args):
    with Count() as count:
        out = fn(*args)
    return count, out


def main() -> None:
    policy = load_policy(golden_checkpoint(Path("/tmp/rise-bench/golden.ckpt"))).eval()
    frame = RecordedFrames(default_frames()).frame(0)
    print(f"CPU: {cpu_flags()}\n")
    print(
        "| stage (one frame, batch 1) | torch ops | not views (>= 1 kernel each on CUDA) "
        "| may wait for the GPU | copies to the GPU (wait too) |"
    )
    print("|---|---|---|---|---|")
    with torch.inference_mode(), ExitStack() as cuda_like:
        # CUDA runs the torch code: no compiled kernels, the dense gather (conv.sparse_conv's choice there)
        cuda_like.enter_context(mock.patch.object(sparse_kernel, "available", lambda: False))
        cuda_like.enter_context(mock.patch.object(kernel_map, "reads_back_free", lambda device: False))
        dense = conv.sparse_conv
        cuda_like.enter_context(
            mock.patch(
                "rise_serve.model.sparse.layers.sparse_conv", lambda s, *a: dense("dense" if s == "auto" else s, *a)
            )
        )
        preprocess = make_preprocessor("fast")
        preprocess.frame(frame, ProcessingConfig())  # first calls pay one-off work (caches)
        count, cloud = counted(preprocess.frame, frame, ProcessingConfig())
        print(count.row("fast preprocessing"))

        def encoder():
            return policy.sparse_encoder(collate([cloud]), 1, [cloud.coords])

        encoder()
        count, tokens = counted(encoder)
        print(count.row("collate + sparse encoder (dense)"))
        count, readout = counted(TransformerGraph(policy).eval(), tokens.tokens, tokens.pos, tokens.padding_mask)
        print(count.row(f"transformer ({tokens.tokens.shape[1]} padded tokens)"))
        noise = torch.zeros(1, policy.config.num_action, policy.config.action_dim)
        for label, film_table in (
            ("sampler, 20 steps: model's DDIMSampler", False),
            ("sampler: FilmTableSampler", True),
        ):
            count, _ = counted(SamplerGraph(policy, film_table=film_table).eval(), readout, noise)
            print(count.row(label))


if __name__ == "__main__":
    main()
