"""SSIM of two pictures (Wang, Bovik, Sheikh, Simoncelli 2004), for render-based quality.

The structural similarity of two grayscale images x and y is the mean over
windows of

    SSIM(x, y) = (2 mu_x mu_y + C1) (2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1) (s_x^2 + s_y^2 + C2))

with the local means mu, variances s^2 and covariance s_xy weighted by a
circular Gaussian window (standard deviation :data:`SIGMA` = 1.5 pixels,
truncated to :data:`WINDOW` = 11 x 11 and normalized to sum 1), and the
stabilizers ``C1 = (K1 L)^2``, ``C2 = (K2 L)^2`` for the dynamic range L
(255 for 8-bit pictures), ``K1 = 0.01``, ``K2 = 0.03``: the paper's
settings.  As in its reference implementation, only windows wholly inside
the image count ("valid" filtering: an ``(h, w)`` image gives an
``(h - 10, w - 10)`` map), and colour pictures are compared on their
luminance (ITU-R BT.601 weights).  The variances are the window-weighted
second moments less the squared means (no Bessel correction), as there.

Everything is float64 and vectorized: the Gaussian is separable, so each
local moment is two 1-D weighted sums over sliding windows.

:func:`ssim_db` puts an SSIM on the project's dB scale, higher is better:
``-10 log10(1 - SSIM)``, so 0.9 is 10 dB and 0.99 is 20 dB.
"""

from __future__ import annotations

import numpy as np

#: Standard deviation of the Gaussian window, pixels (Wang et al. 2004).
SIGMA = 1.5
#: Side of the square window, pixels: the Gaussian truncated at about 3.3 sigma.
WINDOW = 11
#: The stabilizers' constants: C1 = (K1 L)^2, C2 = (K2 L)^2.
K1, K2 = 0.01, 0.03
#: Luminance weights of R, G, B (ITU-R BT.601, as MATLAB's rgb2gray).
LUMA = np.array([0.299, 0.587, 0.114])
#: Least 1 - SSIM :func:`ssim_db` resolves: identical pictures score 100 dB, not infinity.
DB_FLOOR = 1e-10


def luminance(rgb: np.ndarray) -> np.ndarray:
    """``(h, w) float64`` luminance of an ``(h, w, 3)`` picture, in the input's units.

    An ``(h, w)`` input is already grayscale and is returned as float64.
    """
    a = np.asarray(rgb, dtype=np.float64)
    if a.ndim == 2:
        return a
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a picture is (h, w) or (h, w, 3), not {a.shape}")
    return a @ LUMA


def gaussian_window(size: int = WINDOW, sigma: float = SIGMA) -> np.ndarray:
    """``(size,) float64`` 1-D Gaussian weights centred on the middle sample, summing to 1.

    The 2-D window is its outer product with itself.
    """
    offsets = np.arange(size, dtype=np.float64) - (size - 1) / 2
    weights = np.exp(-(offsets**2) / (2 * sigma**2))
    return weights / weights.sum()


def _filter_valid(image: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Window-weighted sums of ``(h, w)`` ``image`` at every window wholly inside it."""
    size = len(weights)
    rows = np.lib.stride_tricks.sliding_window_view(image, size, axis=0) @ weights
    return np.lib.stride_tricks.sliding_window_view(rows, size, axis=1) @ weights


def ssim_map(
    x: np.ndarray,
    y: np.ndarray,
    data_range: float = 255.0,
    window: int = WINDOW,
    sigma: float = SIGMA,
) -> np.ndarray:
    """``(h - window + 1, w - window + 1) float64``: the SSIM of each window of x against y.

    Parameters
    ----------
    x, y : (h, w) grayscale or (h, w, 3) colour pictures of the same shape,
        any numeric dtype; colour goes to :func:`luminance` first.
    data_range : L, the span of the values (255 for 8-bit pictures).
    window, sigma : the Gaussian window's side (pixels, odd) and standard
        deviation (pixels).
    """
    a, b = luminance(x), luminance(y)
    if a.shape != b.shape:
        raise ValueError(f"pictures of different shapes: {a.shape} and {b.shape}")
    if min(a.shape) < window:
        raise ValueError(f"a {a.shape[1]} x {a.shape[0]} picture is smaller than the window")
    g = gaussian_window(window, sigma)
    mu_a, mu_b = _filter_valid(a, g), _filter_valid(b, g)
    var_a = _filter_valid(a * a, g) - mu_a**2
    var_b = _filter_valid(b * b, g) - mu_b**2
    cov = _filter_valid(a * b, g) - mu_a * mu_b
    c1, c2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / (
        (mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)
    )


def ssim(x: np.ndarray, y: np.ndarray, data_range: float = 255.0) -> float:
    """Mean SSIM of two pictures (the mean of :func:`ssim_map`), at most 1, 1 when equal."""
    return float(np.mean(ssim_map(x, y, data_range)))


def ssim_db(value: float) -> float:
    """``-10 log10(1 - SSIM)``: dB, higher is better; 1 - SSIM floored at :data:`DB_FLOOR`."""
    return float(-10.0 * np.log10(max(1.0 - float(value), DB_FLOOR)))
