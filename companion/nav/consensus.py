"""Which of a few 2-D offsets agree with one another: those near their median.

Shared by the checks that must not be moved by a false match: a map fix 60 m off shifts the
mean of ten by 6 m on its own, but not their median (the component-wise median, Hampel 1974's
breakdown point 1/2). Each offset is judged by its own covariance, so a precise fix is held
tighter than a vague one:

    d_k² = (o_k - med)ᵀ S_k⁻¹ (o_k - med) <= threshold        (Mahalanobis distance, 2 dof)
"""

from __future__ import annotations

import numpy as np


def median_inliers(offsets_ne_m: np.ndarray, covs_ne_m2: np.ndarray, threshold: float
                   ) -> np.ndarray:
    """Boolean mask of the offsets (n x 2, m) within ``threshold`` (a chi-square quantile, 2
    dof) of their component-wise median, each against its own covariance (n x 2 x 2, m²)."""
    offsets = np.asarray(offsets_ne_m, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs_ne_m2, dtype=float).reshape(-1, 2, 2)
    if len(offsets) == 0:
        return np.zeros(0, dtype=bool)
    dev = offsets - np.median(offsets, axis=0)
    d2 = np.einsum("ki,ki->k", dev, np.linalg.solve(covs, dev[:, :, None])[:, :, 0])
    return d2 <= threshold
