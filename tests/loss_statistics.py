"""Sampling error of the measured loss rate and mean burst length of a Gilbert-Elliott chain.

Used by the proxy's tests to check what it measured against the configured
model "within sampling error": the loss indicators of consecutive packets are
correlated, so the i.i.d. ``sqrt(P (1 - P) / n)`` understates the error.
"""

from __future__ import annotations

import numpy as np

from sgi.transport.channel import GilbertElliott


def loss_rate_standard_error(channel: GilbertElliott, n: int) -> float:
    """Asymptotic standard error of the loss rate measured over ``n`` consecutive packets.

    For a stationary two-state chain, ``T^k = 1 pi + lam^k (I - 1 pi)`` with
    ``lam = 1 - p - r``, so with ``l = [1 - k, 1 - h]`` the loss indicators
    have ``Cov(L_0, L_j) = lam^j Var_S(l_S)`` for ``j >= 1`` (the variance of
    the loss probability over the stationary state), and ``Var(L) = P (1 - P)``.
    Summing the covariances,
    ``n Var(mean L) -> P (1 - P) + 2 Var_S(l_S) lam / (1 - lam)``.
    """
    pi = channel.stationary
    ell = channel.loss_probabilities
    loss = channel.loss_rate
    lam = 1.0 - channel.p - channel.r
    var_state = float(pi @ ell**2) - loss**2
    return float(np.sqrt((loss * (1.0 - loss) + 2.0 * var_state * lam / (1.0 - lam)) / n))


def burst_starts(lost: np.ndarray) -> np.ndarray:
    """``(n,) bool``: packet t is lost and packet t - 1 was not (packet -1 counts as kept)."""
    lost = np.asarray(lost, dtype=bool)
    return lost & ~np.concatenate(([False], lost[:-1]))


def mean_burst(lost: np.ndarray) -> float:
    """Losses per run of consecutive losses."""
    lost = np.asarray(lost, dtype=bool)
    return float(lost.sum() / max(burst_starts(lost).sum(), 1))


def batch_means_standard_errors(lost: np.ndarray, batches: int = 40) -> tuple[float, float]:
    """Standard errors of the loss rate and mean burst measured on ``lost``, by batch means.

    The sequence is cut into ``batches`` consecutive batches, long against
    the chain's correlation time, whose means are then nearly independent.
    The mean burst is the ratio ``B = mean(L) / mean(S)`` of the loss and
    burst-start indicators; by the delta method its error is that of the mean
    of ``Z = (L - B S) / mean(S)``, whose batch means are used the same way.

    Returns
    -------
    (float, float)
        Standard errors of ``mean(lost)`` and of :func:`mean_burst`.
    """
    lost = np.asarray(lost, dtype=float)
    starts = burst_starts(lost > 0).astype(float)
    usable = len(lost) - len(lost) % batches
    loss_batches = lost[:usable].reshape(batches, -1).mean(axis=1)
    ratio = lost.mean() / starts.mean()
    z = (lost - ratio * starts) / starts.mean()
    z_batches = z[:usable].reshape(batches, -1).mean(axis=1)
    scale = 1.0 / np.sqrt(batches)
    return float(loss_batches.std(ddof=1) * scale), float(z_batches.std(ddof=1) * scale)
