"""Similarity alignment of 2-D landmark shapes and generalised Procrustes analysis.

A pose is the 4-vector ``(a, b, tx, ty)`` of the similarity
``x' = [[a, -b], [b, a]] @ x + (tx, ty)``: scale ``s = hypot(a, b)``,
rotation ``atan2(b, a)``. It is linear in its parameters, which suits coding and
interpolation better than (s, theta).

References
----------
Gower, "Generalized Procrustes analysis", Psychometrika 40, 1975.
Cootes, Taylor, Cooper and Graham, "Active shape models - their training and
application", CVIU 61(1), 1995 (section 3: aligning the training set).
"""

from __future__ import annotations

import numpy as np

IDENTITY_POSE = np.array([1.0, 0.0, 0.0, 0.0])


def apply_pose(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``points`` (..., 2) through the similarity ``pose``."""
    a, b, tx, ty = pose
    x, y = points[..., 0], points[..., 1]
    return np.stack([a * x - b * y + tx, b * x + a * y + ty], axis=-1)


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """The similarity that undoes ``pose``."""
    a, b, tx, ty = pose
    d = a * a + b * b
    ia, ib = a / d, -b / d
    return np.array([ia, ib, -(ia * tx - ib * ty), -(ib * tx + ia * ty)])


def compose_poses(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """The pose of ``outer(inner(x))``."""
    a1, b1, x1, y1 = outer
    a2, b2, x2, y2 = inner
    return np.array([a1 * a2 - b1 * b2, a1 * b2 + b1 * a2,
                     a1 * x2 - b1 * y2 + x1, b1 * x2 + a1 * y2 + y1])


def align_similarity(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The pose minimising ``|apply_pose(pose, source) - target|^2`` (least squares).

    Closed form in complex arithmetic: with centred points as complex numbers,
    the optimal ``a + ib`` is ``<source, target> / |source|^2``.
    """
    zs = source[:, 0] + 1j * source[:, 1]
    zt = target[:, 0] + 1j * target[:, 1]
    ms, mt = zs.mean(), zt.mean()
    zs0 = zs - ms
    w = np.vdot(zs0, zt - mt) / np.vdot(zs0, zs0).real
    t = mt - w * ms
    return np.array([w.real, w.imag, t.real, t.imag])


def align_similarity_batch(sources: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``align_similarity`` of every shape in ``sources`` (n, p, 2) onto ``target``: (n, 4)."""
    zs = sources[..., 0] + 1j * sources[..., 1]
    zt = target[:, 0] + 1j * target[:, 1]
    ms = zs.mean(axis=1, keepdims=True)
    mt = zt.mean()
    zs0 = zs - ms
    w = (np.conj(zs0) * (zt - mt)).sum(axis=1) / (np.abs(zs0) ** 2).sum(axis=1)
    t = mt - w * ms[:, 0]
    return np.stack([w.real, w.imag, t.real, t.imag], axis=1)


def normalise_shape(shape: np.ndarray) -> np.ndarray:
    """Centre ``shape`` on the origin and scale it to unit Frobenius norm."""
    centred = shape - shape.mean(axis=0)
    return centred / np.linalg.norm(centred)


def generalised_procrustes(shapes: np.ndarray, tol: float = 1e-10,
                           max_iter: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Align ``shapes`` (n, p, 2) to their common mean by similarity transforms.

    Returns ``(mean, aligned, poses)``: the mean shape (centred, unit norm, its
    orientation that of the first shape), the aligned shapes (n, p, 2) in the
    mean's frame, and per shape the pose that maps its aligned shape back onto
    the input, so ``apply_pose(poses[i], aligned[i]) == shapes[i]``.
    """
    shapes = np.asarray(shapes, dtype=np.float64)
    if shapes.ndim != 3 or shapes.shape[2] != 2 or len(shapes) < 1:
        raise ValueError(f"shapes: expected (n, points, 2), got {shapes.shape}")
    mean = normalise_shape(shapes[0])
    for _ in range(max_iter):
        to_mean = align_similarity_batch(shapes, mean)
        aligned = np.stack([apply_pose(p, s) for p, s in zip(to_mean, shapes)])
        new_mean = normalise_shape(aligned.mean(axis=0))
        # Keep the mean's orientation fixed to the previous estimate, otherwise
        # the iteration is free to rotate the whole set.
        new_mean = normalise_shape(apply_pose(align_similarity(new_mean, mean), new_mean))
        change = np.linalg.norm(new_mean - mean)
        mean = new_mean
        if change < tol:
            break
    to_mean = align_similarity_batch(shapes, mean)
    aligned = np.stack([apply_pose(p, s) for p, s in zip(to_mean, shapes)])
    poses = np.stack([invert_pose(p) for p in to_mean])
    return mean, aligned, poses
