"""Vectorised ray casting against oriented boxes (the slab method)."""

from __future__ import annotations

import numpy as np

from .geometry import Box


def ray_box(origin: np.ndarray, directions: np.ndarray, box: Box) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance t [N] (inf where a ray misses) and the outward normal [N, 3] at the entry point.

    Rays are origin + t * directions[i] (directions need not be unit: t is in their units,
    so camera rays with a unit z component give the z-depth directly). A ray starting
    inside the box counts as a miss: cameras and their near plane are never inside.
    """
    local_origin = (origin - box.centre) @ box.rotation  # [3]
    local_dir = directions @ box.rotation  # [N, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / local_dir
        t1 = (-box.half - local_origin) * inverse
        t2 = (box.half - local_origin) * inverse
    near = np.minimum(t1, t2)
    far = np.maximum(t1, t2)
    # A ray parallel to a slab (direction 0 there) gives nan when its origin lies on the slab's face.
    near = np.where(np.isnan(near), -np.inf, near)
    far = np.where(np.isnan(far), np.inf, far)
    t_near = near.max(axis=1)
    t_far = far.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    t = np.where(hit, t_near, np.inf)
    axis = near.argmax(axis=1)
    sign = -np.sign(local_dir[np.arange(len(axis)), axis])
    local_normal = np.zeros_like(local_dir)
    local_normal[np.arange(len(axis)), axis] = sign
    return t, local_normal @ box.rotation.T
