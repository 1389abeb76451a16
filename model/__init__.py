"""The RISE policy in plain PyTorch: official checkpoints load and give the official actions.

Submodules: `sparse` (MinkowskiEngine-compatible sparse convolution), `encoder`, `transformer`,
`unet`, `ddim`, `diffusion`, `policy` (the network), `checkpoint` (strict loading),
`preprocess` / `postprocess` (the official eval pipeline), `inference` (the eager pipeline).
"""
