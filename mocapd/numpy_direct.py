"""numpy's C entry points without their Python dispatch layers, for per-frame paths.

At a tracker's frame rate every frame runs with cold caches, and a numpy function's
Python-level dispatch (``np.einsum`` looking for ``optimize``, ``np.concatenate`` and
``np.copyto`` and ``np.vdot``'s array-function override check, ``np.clip``'s wrapper)
costs as much as
the small array operation behind it. Each name falls back to the public function where
numpy lays itself out differently; ``tests/leaves/test_numpy_direct.py`` holds each to
the public function's results.
"""

from __future__ import annotations

import numpy as np

try:  # np.einsum without its Python wrapper (which only looks for ``optimize``)
    from numpy._core.multiarray import c_einsum as einsum
except ImportError:  # pragma: no cover - another numpy layout
    einsum = np.einsum

try:  # the clip ufunc itself, without np.clip's Python wrapper
    from numpy._core.umath import clip
except ImportError:  # pragma: no cover - another numpy layout
    clip = np.clip

#: np.concatenate, np.copyto and np.vdot without the array-function dispatch
concatenate = getattr(np.concatenate, "_implementation", np.concatenate)
copyto = getattr(np.copyto, "_implementation", np.copyto)
vdot = getattr(np.vdot, "_implementation", np.vdot)

__all__ = ["clip", "concatenate", "copyto", "einsum", "vdot"]
