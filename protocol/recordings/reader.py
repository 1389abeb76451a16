"""Recorded-frame folders: `color/NNNNNN.png`, `depth/NNNNNN.png` (16-bit), `intrinsics.json`."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from ..frames import RGBD, Intrinsics
from ..images import as_uint16

LAYOUT = "color/NNNNNN.png, depth/NNNNNN.png (16-bit) and intrinsics.json"


class RecordedFrames:
    """Random access to a recorded-frame folder; frames load lazily."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        meta_path = self.root / "intrinsics.json"
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root} is not a folder: a recorded-frame folder has {LAYOUT}")
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path} not found: a recorded-frame folder has {LAYOUT}")
        try:
            meta = json.loads(meta_path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{meta_path} is not valid JSON ({exc})") from None
        missing = [k for k in ("fx", "fy", "cx", "cy", "depth_scale") if not isinstance(meta, dict) or k not in meta]
        if missing:
            raise ValueError(
                f"{meta_path} lacks {missing} (fx, fy, cx, cy in pixels; depth_scale in metres per depth unit)"
            )
        try:
            self.intrinsics = Intrinsics(*(float(meta[k]) for k in ("fx", "fy", "cx", "cy")))
            self.depth_scale = float(meta["depth_scale"])
            self.capture_times: dict[int, float] = {
                int(Path(f.get("color", f"{i:06d}")).stem): float(f["capture_time"])
                for i, f in enumerate(meta.get("frames", []))
                if "capture_time" in f
            }
        except (TypeError, ValueError, AttributeError) as exc:  # null, text, a frame entry that is no map
            raise ValueError(
                f"{meta_path} has a value that is not a number ({exc}): fx, fy, cx, cy, depth_scale and each "
                "frame's capture_time are numbers, each frame entry a map"
            ) from None
        self.indices = sorted(int(p.stem) for p in (self.root / "color").glob("*.png"))
        if not self.indices:
            raise ValueError(f"no colour frames in {self.root / 'color'}")

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[RGBD]:
        for index in self.indices:
            yield self.frame(index)

    def color_path(self, index: int) -> Path:
        return self.root / "color" / f"{index:06d}.png"

    def depth_path(self, index: int) -> Path:
        return self.root / "depth" / f"{index:06d}.png"

    def frame(self, index: int) -> RGBD:
        """Frame `index` (the number in its file name)."""
        color_path, depth_path = self.color_path(index), self.depth_path(index)
        for path in (color_path, depth_path):
            if not path.is_file():
                raise FileNotFoundError(f"{path} not found (frames available: {self.indices[0]}..{self.indices[-1]})")
        color = _read_png(color_path, lambda img: np.asarray(img.convert("RGB")))
        depth = _read_png(depth_path, lambda img: as_uint16(np.asarray(img)))
        return RGBD(
            color=color,
            depth=depth,
            intrinsics=self.intrinsics,
            depth_scale=self.depth_scale,
            capture_time=self.capture_times.get(index, 0.0),
        )


def _read_png(path: Path, to_array: Callable[[Image.Image], np.ndarray]) -> np.ndarray:
    """`to_array` of the image at `path`; ValueError naming the file when it is no readable image of that kind."""
    try:
        with Image.open(path) as img:
            return to_array(img)
    except OSError as exc:  # empty, cut short, not an image
        raise ValueError(f"{path} is not a readable image ({type(exc).__name__}); record it again") from None
    except ValueError as exc:  # e.g. a depth image that is not 16-bit
        raise ValueError(f"{path}: {exc}") from None
