"""Recorded-frame folders: `color/NNNNNN.png`, `depth/NNNNNN.png` (16-bit), `intrinsics.json`.

`reader` (RecordedFrames), `writer` (FrameRecorder), `realsense` (capture from an Intel
RealSense, the optional `realsense` extra) and `cli` (rise-record).
"""
