"""χ² quantiles without importing ``scipy.stats`` (which takes about 0.8 s, most of a run's start-up).

:func:`chi2_ppf` computes what ``scipy.stats.chi2.ppf`` computes — ``2 P⁻¹(dof/2, p)`` with ``P⁻¹`` the inverse
regularised lower incomplete gamma function, ``scipy.special.gammaincinv`` — with its edge values (``p = 0``: 0,
``p = 1``: inf, ``dof <= 0`` or ``p`` outside [0, 1]: nan), to the bit. :data:`chi2` stands in for
``scipy.stats.chi2`` where only ``chi2.ppf`` is used.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def chi2_ppf(p: ArrayLike, dof: ArrayLike) -> NDArray[np.float64] | np.float64:
    """The ``p`` quantile of χ²(``dof``) (broadcast; a scalar for scalar arguments)."""
    from scipy.special import gammaincinv

    p_, k = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(dof, dtype=float))
    out = np.full(p_.shape, np.nan)
    ok = (k > 0) & (p_ > 0) & (p_ < 1)
    out[ok] = 2 * gammaincinv(k[ok] / 2, p_[ok])
    out[(k > 0) & (p_ == 0)] = 0.0
    out[(k > 0) & (p_ == 1)] = np.inf
    return out[()]


class _Chi2:
    """``scipy.stats.chi2``'s ``ppf``."""

    @staticmethod
    def ppf(p: ArrayLike, dof: ArrayLike) -> NDArray[np.float64] | np.float64:
        return chi2_ppf(p, dof)


chi2 = _Chi2()
