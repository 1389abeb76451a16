"""A function of fixed-shape tensors, replayed from a CUDA graph on CUDA.

The 20-step sampler launches thousands of small kernels; at batch 1 their launch cost, not
the arithmetic, sets the GPU time. A CUDA graph records the launches once and replays them
with one call. Graphs read and write fixed memory, so every call copies its inputs into
static buffers and returns views of static outputs (copy them before the next call).

On the CPU the same object calls the function on the same static buffers, so the buffer
handling is exercised by the CPU test suite; only the capture itself is CUDA-only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

_WARMUP_CALLS = 3  # lets lazy initialisation (cuBLAS handles, workspaces) happen outside the capture


class StaticCall:
    """fn(*inputs) for inputs of fixed shapes and dtypes, on `device`."""

    def __init__(
        self,
        fn: Callable[..., torch.Tensor],
        examples: Sequence[torch.Tensor],
        device: torch.device,
        pool: tuple[int, int] | None = None,
        capture: bool = True,
    ):
        """capture: on CUDA, record a graph to replay (False: call `fn` on the static buffers)."""
        self.fn = fn
        self.inputs = [torch.zeros_like(e, device=device) for e in examples]
        for buffer, example in zip(self.inputs, examples, strict=True):
            buffer.copy_(example)
        self.graph: torch.cuda.CUDAGraph | None = None
        self.output: torch.Tensor | None = None
        if device.type == "cuda" and capture:
            self._capture(pool)

    def _capture(self, pool: tuple[int, int] | None) -> None:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(_WARMUP_CALLS):
                self.fn(*self.inputs)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, pool=pool):
            self.output = self.fn(*self.inputs)

    def shapes(self) -> list[tuple[int, ...]]:
        return [tuple(b.shape) for b in self.inputs]

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        if [tuple(x.shape) for x in inputs] != self.shapes():
            raise ValueError(f"static call expects shapes {self.shapes()}, got {[tuple(x.shape) for x in inputs]}")
        for buffer, x in zip(self.inputs, inputs, strict=True):
            buffer.copy_(x)
        if self.graph is None:
            return self.fn(*self.inputs)
        self.graph.replay()
        assert self.output is not None
        return self.output
