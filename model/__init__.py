"""The RISE policy in plain PyTorch: official checkpoints load and give the official actions.

Submodules: `sparse` (MinkowskiEngine-compatible sparse convolution), `encoder`, `transformer`,
`unet`, `ddim`, `diffusion`, `policy` (the network), `checkpoint` (strict loading),
`preprocess` (strategies: `preprocess_exact` replays open3d with `backproject`, `voxel_grid`
and `stl_hash_order`; `preprocess_open3d`; `preprocess_fast`) and `cloud` / `postprocess` (the
official eval pipeline), `inference` (the eager pipeline).
"""
