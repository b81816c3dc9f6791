"""A flat triangulated grid, the test surface of the follow-step tests."""
import numpy as np


def grid(n: int, size: float = 0.2, z: float = 0.0, flip: bool = False):
    """(vertices (n*n, 3), faces (2 (n-1)^2, 3)): a flat grid of side ``size`` metres at height
    z, normals +z (-z: ``flip``)."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return v, (faces[:, ::-1] if flip else faces)
