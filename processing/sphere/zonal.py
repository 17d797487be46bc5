"""Exact quadrature of isotropic (zonal) kernels over an equirect map, by FFT along azimuth.

For a kernel that depends only on the cosine between an output direction R and a source
direction l, k(R . l), the integral

    out(R) = sum_l k(R . l) f(l) dOmega(l)

over every source pixel is, on the equirect grid, a circular convolution along each row: R . l
depends on the two rows and on the azimuth difference only. So out = sum over source rows of a 1-D
circular convolution, done for all rows at once in the Fourier domain: for each azimuthal
frequency m, OUT[:, m] = K[:, :, m] @ F[:, m]. The cost is H_out x H_src x (W/2 + 1) per channel;
it is the same sum a brute-force integral computes, not an approximation of it.

The irradiance (cosine) kernel and the GGX split-sum kernel both have this form.
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from processing.sphere import equirect

_KERNELS: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_MAX_CACHED = 24


def _row_angles(h: int) -> np.ndarray:
    return (np.arange(h, dtype=np.float64) + 0.5) / h * np.pi


SPECTRUM_TOL = 1e-5


def kernel_spectrum(key: tuple, h_out: int, h_src: int, w: int,
                    k: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Real spectra (M, h_out, h_src) float32 of k(cos) * dOmega, and the row sums (h_out,), cached.

    Stored frequency-major so that ``convolve`` is one batched matrix product without copies.
    M <= w//2+1: the azimuthal frequencies past M are dropped where, for every output row, the sum
    of their magnitudes is at most ``SPECTRUM_TOL`` of the row's kernel sum. For a map f >= 0 a
    frequency's coefficient is at most the row's mean, so what is dropped is below 2e-5 of the
    output a map of those row means would give. A sharp lobe (GGX at roughness 0.25) keeps about
    half its frequencies; a wide one keeps all of them (nothing is gained, nothing lost).
    """
    full = (key, h_out, h_src, w)
    hit = _KERNELS.get(full)
    if hit is not None:
        _KERNELS.move_to_end(full)
        return hit
    to = _row_angles(h_out)
    ts = _row_angles(h_src)
    dphi = np.arange(w, dtype=np.float64) * (2.0 * np.pi / w)
    cos_dphi = np.cos(dphi)[None, :]
    sa = equirect.row_solid_angle(h_src, w)[:, None]
    spec = np.empty((w // 2 + 1, h_out, h_src), dtype=np.float32)
    sums = np.empty(h_out, dtype=np.float64)
    for i in range(h_out):
        c = (np.sin(to[i]) * np.sin(ts))[:, None] * cos_dphi + (np.cos(to[i]) * np.cos(ts))[:, None]
        kv = k(np.clip(c, -1.0, 1.0)) * sa
        sums[i] = kv.sum()
        # The kernel is even in the azimuth difference, so its spectrum is real.
        spec[:, i, :] = np.fft.rfft(kv, axis=1).real.T
    out = (_trim(spec, sums), sums)
    _KERNELS[full] = out
    if len(_KERNELS) > _MAX_CACHED:
        _KERNELS.popitem(last=False)
    return out


def _trim(spec: np.ndarray, sums: np.ndarray) -> np.ndarray:
    """The leading frequencies of ``spec`` that ``kernel_spectrum``'s tolerance keeps."""
    mag = np.abs(spec).sum(axis=2, dtype=np.float64)  # (M, h_out)
    tail = np.cumsum(mag[::-1], axis=0)[::-1]  # tail[m, i]: frequencies m and above, row i
    ok = (tail <= SPECTRUM_TOL * np.abs(sums)[None, :]).all(axis=1)
    m = int(np.argmax(ok)) if ok.any() else spec.shape[0]
    return np.ascontiguousarray(spec[:max(m, 1)])


def convolve(f: np.ndarray, spec: np.ndarray, h_out: int) -> np.ndarray:
    """out[i, j] = sum_{k,l} K[i, k, j - l] f[k, l] for f (H_src, W, C); returns (h_out, W, C) float32.

    Single precision throughout (the products are float32; the batched product always was): the
    FFTs are exact to float32 rounding of the row sums.
    """
    h_src, w, c = f.shape
    m = spec.shape[0]
    F = np.fft.rfft(np.asarray(f, dtype=np.float32), axis=1)[:, :m]  # (H_src, M, C) complex64
    # Real and imaginary parts side by side: one batched product (M, H_out, H_src) @ (M, H_src, 2C).
    Fm = np.concatenate([F.real, F.imag], axis=2).transpose(1, 0, 2)
    out = np.matmul(spec, Fm)  # (M, H_out, 2C)
    out_hat = np.empty((h_out, m, c), np.complex64)
    out_hat.real = out[..., :c].transpose(1, 0, 2)
    out_hat.imag = out[..., c:].transpose(1, 0, 2)
    return np.fft.irfft(out_hat, n=w, axis=1).astype(np.float32, copy=False)  # zero-padded past M


def cosine_kernel(c: np.ndarray) -> np.ndarray:
    return np.maximum(c, 0.0)


def ggx_split_sum_kernel(roughness: float) -> Callable[[np.ndarray], np.ndarray]:
    """D(h) max(0, R.l) with N = V = R (Karis 2013), as a function of R.l; alpha = roughness^2."""
    a2 = max(float(roughness), 1e-3) ** 4

    def k(c: np.ndarray) -> np.ndarray:
        # (N.H)^2 = (1 + c) / 2 for the half vector of R and l; D = a2 / (pi (nh2 (a2 - 1) + 1)^2),
        # the denominator written around c = 1 (where it is a2) so that it never cancels.
        t = a2 + 0.5 * (1.0 - a2) * (1.0 - c)
        return (a2 / np.pi) * np.maximum(c, 0.0) / (t * t)

    return k


def phong_exponent(roughness: float) -> float:
    """Phong exponent matching GGX at the lobe peak (Walter et al. 2007): n = 2 / alpha^2 - 2."""
    a = max(float(roughness), 1e-3) ** 2
    return max(2.0 / (a * a) - 2.0, 0.0)


def phong_kernel(roughness: float) -> Callable[[np.ndarray], np.ndarray]:
    """The seed paper's Phong-lobe prefilter: (n + 1) / (2 pi) max(0, R.l)^n (normalised lobe)."""
    n = phong_exponent(roughness)

    def k(c: np.ndarray) -> np.ndarray:
        return (n + 1.0) / (2.0 * np.pi) * np.maximum(c, 0.0) ** n

    return k


KERNELS = {"ggx": ggx_split_sum_kernel, "phong": phong_kernel}
