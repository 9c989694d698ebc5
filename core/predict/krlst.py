"""Kernel Recursive Least-Squares Tracker (KRLST) with several outputs sharing one dictionary.

Van Vaerenbergh, Lazaro-Gredilla, Santamaria, "Kernel Recursive Least-Squares Tracker for Time-Varying
Regression", IEEE TNNLS 23(8), 2012; the algorithm of its reference code (KAFBOX ``krlst.m``, B2P
forgetting; kmbox ``km_krlst.m`` for UI forgetting), written out in docs/method.md ("KRLST").

Model: f ~ GP(0, k) with the unit-amplitude Gaussian kernel k(x, x') = exp(-|x - x'|^2 / (2 s^2)),
``s = length_scale``; y = f(x) + noise with noise-to-signal ratio c = ``regularization``. For the
dictionary D = {x_1..x_m} the tracker keeps the posterior N(mu, Sigma) of f(D), Q = (K_DD + eps I)^-1
(eps = ``jitter``) and the signal power s02 (it scales variances only). With n outputs, Q, Sigma, D and
K_DD are shared (they do not depend on y); mu is (m, n) and s02 an n-vector.

``update(x_t, y_t)`` (c = regularization, lambda = forgetting):

1. forget: B2P ``Sigma <- lambda Sigma + (1 - lambda)(K_DD + eps I)``, ``mu <- sqrt(lambda) mu``;
   UI ``Sigma <- Sigma / lambda``.
2. predict: k_t = k(D, x_t); q = Q k_t; y_hat = mu^T q; gamma2 = max(1 + eps - k_t^T q, 0); h = Sigma q;
   sf2 = max(gamma2 + q^T h, 0); sy2 = c + sf2.
3. add x_t tentatively: Q <- [[Q, 0], [0, 0]] + p p^T / gamma2 with p = [q; -1];
   mu <- [mu; y_hat^T] + [h; sf2] (y_t - y_hat)^T / sy2; Sigma <- [[Sigma, h], [h^T, sf2]] - [h; sf2][h; sf2]^T / sy2.
4. signal power: num += lambda (y_t - y_hat)^2 / sy2 (per output); den += lambda; s02 = num / den.
5. prune when m + 1 > budget or gamma2 < eps: if gamma2 < eps drop the new basis, otherwise drop
   r = argmin_i sum_outputs |(Q mu)_i| / Q_ii (ties: lowest index). Dropping the new basis is the
   "reduced update" (Q stays the old Q); dropping an old one is a Schur downdate
   Q <- Q[keep, keep] - Q[keep, r] Q[r, keep] / Q[r, r]. The order of the kept bases is preserved.

The first sample: k = 1 + eps; Q = 1/k; mu = y k/(k + c); Sigma = k - k^2/(k + c); num = y^2/(k + c); den = 1.

``predict(X)``: k = k(D, x); mean = k^T Q mu; var = s02 (c + max(1 + eps + k^T (Q Sigma Q - Q) k, 0)).

Timing convention: ``predict(x_t)`` reads the model trained on samples up to t-1 (it does not apply the
forgetting of step t, which happens inside ``update``); ``update(x_t, y_t)`` consumes sample t. Demos and
the Smith predictor predict *before* training on a sample (prequential error).

Implementation: K_DD is cached (a row and column inserted, then dropped on prune) so a step costs
O(budget^2 * n_outputs + budget * d); all state lives in buffers preallocated to budget + 1 in
``reset()``; the update and predict kernels are compiled with numba, without fast-math, in a fixed
summation order, so results do not depend on the CPU's SIMD width. Q, Sigma and K_DD are kept
exactly symmetric. B2P forgets towards a zero-mean, unit-variance prior, so inputs and targets should
be normalised by the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from common.config import build, to_dict
from common.errors import ConfigError, InputError

__all__ = ["KRLST", "KRLSTParams", "gaussian_kernel"]

MODES = ("b2p", "ui")

# Update outcomes (returned by the kernel, counted by the object).
_GREW, _REDUCED_GAMMA, _PRUNED_OLD, _REDUCED_PRUNE, _BAD_INPUT = 0, 1, 2, 3, -1


@dataclass(frozen=True)
class KRLSTParams:
    """KRLST hyper-parameters (KAFBOX name in brackets).

    budget [M]: dictionary size limit; forgetting [lambda] in (0, 1]; regularization [sn2, the paper's
    nu]: noise-to-signal ratio c > 0; length_scale [kernelpar s] > 0 of exp(-|x-x'|^2 / (2 s^2));
    jitter [eps] > 0 (keep >= 1e-8 in float64); mode: "b2p" (back-to-prior, default) or "ui"
    (uncertainty injection, winds up). The budget is the paper's; forgetting, regularization and length scale
    are ``softsmith tune``'s then ``softsmith refine``'s (docs/calibration.md, "Predictor"), for inputs
    normalised by the predictor's default normalisation.
    """

    budget: int = 80
    forgetting: float = 0.99999984
    regularization: float = 0.00108
    length_scale: float = 18.0
    jitter: float = 1e-6
    mode: str = "b2p"

    def __post_init__(self) -> None:
        if isinstance(self.budget, bool) or not isinstance(self.budget, int) or not self.budget >= 1:
            raise ConfigError(f"krlst.budget must be an integer >= 1, got {self.budget!r}")
        if not 0.0 < self.forgetting <= 1.0:
            raise ConfigError(f"krlst.forgetting must be in (0, 1], got {self.forgetting!r}")
        if not (self.regularization > 0 and math.isfinite(self.regularization)):
            raise ConfigError(f"krlst.regularization must be a finite number > 0, got {self.regularization!r}")
        if not (self.length_scale > 0 and math.isfinite(self.length_scale)):
            raise ConfigError(f"krlst.length_scale must be a finite number > 0, got {self.length_scale!r}")
        if not (self.jitter > 0 and math.isfinite(self.jitter)):
            raise ConfigError(f"krlst.jitter must be a finite number > 0, got {self.jitter!r}")
        if self.mode not in MODES:
            raise ConfigError(f"krlst.mode must be one of {', '.join(MODES)}, got {self.mode!r}")


def gaussian_kernel(a: np.ndarray, b: np.ndarray, length_scale: float) -> np.ndarray:
    """k(a_i, b_j) = exp(-|a_i - b_j|^2 / (2 s^2)) for a (n, d), b (l, d) -> (n, l). Plain numpy helper."""
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    return np.exp(-d2 / (2.0 * length_scale**2))


# ---------------------------------------------------------------------------------------------------
# Compiled kernels. They work on the leading m rows/columns of the preallocated buffers. Layouts are
# chosen so every inner loop is elementwise over contiguous memory (the compiler vectorises it without
# reassociating sums, so results do not depend on the CPU's SIMD width):
# - dic_t is the dictionary transposed, (d, capacity); mu_t is mu transposed, (n_outputs, capacity);
# - Q, Sigma and K_DD are kept exactly symmetric, so A v is accumulated as sum_j v_j A[j, :].


@njit(cache=True)
def _kernel_vector(dic_t, m, x, inv_2s2, out):  # pragma: no cover - compiled
    """out[i] = exp(-|D_i - x|^2 / (2 s^2)) for i < m, from the differences (not |a|^2 + |b|^2 - 2ab)."""
    for i in range(m):
        out[i] = 0.0
    for j in range(x.shape[0]):
        xj = x[j]
        row = dic_t[j]
        for i in range(m):
            diff = row[i] - xj
            out[i] += diff * diff
    for i in range(m):
        out[i] = np.exp(-out[i] * inv_2s2)


@njit(cache=True)
def _symv(a, m, v, out):  # pragma: no cover - compiled
    """out[:m] = A[:m, :m] v[:m] for symmetric A, as sum_j v_j A[j, :m] (j ascending)."""
    for i in range(m):
        out[i] = 0.0
    for j in range(m):
        vj = v[j]
        row = a[j]
        for i in range(m):
            out[i] += row[i] * vj


@njit(cache=True)
def _symm(a, m, v_t, out_t):  # pragma: no cover - compiled
    """out_t[o, :m] = A[:m, :m] v_t[o, :m] for every row o of v_t; one pass over A (symmetric)."""
    n = v_t.shape[0]
    for o in range(n):
        for i in range(m):
            out_t[o, i] = 0.0
    for j in range(m):
        row = a[j]
        for o in range(n):
            vj = v_t[o, j]
            out = out_t[o]
            for i in range(m):
                out[i] += row[i] * vj


@njit(cache=True)
def _dot(a, b, m):  # pragma: no cover - compiled
    acc = 0.0
    for i in range(m):
        acc += a[i] * b[i]
    return acc


@njit(cache=True)
def _all_finite(v):  # pragma: no cover - compiled
    for i in range(v.shape[0]):
        if not np.isfinite(v[i]):
            return False
    return True


@njit(cache=True)
def _leading_finite(a, rows, cols):  # pragma: no cover - compiled
    """Every a[:rows, :cols] finite. An AND over |a_ij| <= DBL_MAX (False for NaN and Inf): no early exit and
    no floating-point sum, so the compiler vectorises it."""
    ok = True
    for i in range(rows):
        row = a[i]
        for j in range(cols):
            ok &= abs(row[j]) <= 1.7976931348623157e308
    return ok


@njit(cache=True)
def _state_healthy(dic_t, kdd, q_inv, sigma, mu_t, num, s02, den, m):  # pragma: no cover - compiled
    """Every value of the trained state finite, and, once trained, den > 0 and s02 >= 0."""
    ok = (_leading_finite(dic_t, dic_t.shape[0], m) & _leading_finite(kdd, m, m) & _leading_finite(q_inv, m, m)
          & _leading_finite(sigma, m, m) & _leading_finite(mu_t, mu_t.shape[0], m))
    for v in (num, s02, den):
        for j in range(v.shape[0]):
            ok &= abs(v[j]) <= 1.7976931348623157e308
    if not ok or m == 0:
        return ok
    if not den[0] > 0.0:
        return False
    for j in range(s02.shape[0]):
        if not s02[j] >= 0.0:
            return False
    return True


@njit(cache=True)
def _remove_basis(mat, m1, r):  # pragma: no cover - compiled
    """Delete row and column r of the leading m1 x m1 block in place, keeping the order of the rest.

    Rows above r only shift their right part left; rows below r move up one row. Every destination
    lies before its source in row-major order, so no value is overwritten before it is read.
    """
    for i in range(r):
        for j in range(r, m1 - 1):
            mat[i, j] = mat[i, j + 1]
    for i in range(r + 1, m1):
        for j in range(r):
            mat[i - 1, j] = mat[i, j]
        for j in range(r, m1 - 1):
            mat[i - 1, j] = mat[i, j + 1]


@njit(cache=True)
def _remove_column(mat, m1, r):  # pragma: no cover - compiled
    """Delete column r of the leading m1 columns of every row in place, keeping the order."""
    for i in range(mat.shape[0]):
        for j in range(r, m1 - 1):
            mat[i, j] = mat[i, j + 1]


@njit(cache=True)
def _grow_q(q_inv, m, q, inv_g):  # pragma: no cover - compiled
    """Q <- [[Q, 0], [0, 0]] + p p^T / gamma2, p = [q; -1], in place on the leading (m+1) block."""
    for i in range(m):
        qi = q[i]
        row = q_inv[i]
        for j in range(m):
            row[j] += inv_g * (qi * q[j])
        q_inv[i, m] = -(inv_g * qi)
        q_inv[m, i] = -(inv_g * qi)
    q_inv[m, m] = inv_g


@njit(cache=True)
def _update_kernel(
    dic_t, kdd, q_inv, sigma, mu_t, num, s02, den, x, y, m, budget, lam, c, eps, inv_2s2, b2p, work, work_o, qmu
):  # pragma: no cover - compiled
    """One KRLST training step on (x, y); returns (new dictionary size, outcome code).

    Non-finite x or y returns (m, _BAD_INPUT) before anything is touched.
    """
    n_out = y.shape[0]
    if not (_all_finite(x) and _all_finite(y)):
        return m, _BAD_INPUT
    d = x.shape[0]

    if m == 0:  # first sample
        k = 1.0 + eps
        q_inv[0, 0] = 1.0 / k
        sigma[0, 0] = k - k * k / (k + c)
        for o in range(n_out):
            mu_t[o, 0] = y[o] * k / (k + c)
            num[o] = y[o] * y[o] / (k + c)
            s02[o] = num[o]
        den[0] = 1.0
        for j in range(d):
            dic_t[j, 0] = x[j]
        kdd[0, 0] = 1.0
        return 1, _GREW

    # 2. (first half) k_t and q = Q k_t depend neither on Sigma nor on mu
    kt = work[0]
    q = work[1]
    h = work[2]
    _kernel_vector(dic_t, m, x, inv_2s2, kt)
    _symv(q_inv, m, kt, q)

    # 1. forget, fused with h = Sigma q over the forgotten rows (one pass over Sigma)
    one_m_lam = 1.0 - lam
    for i in range(m):
        h[i] = 0.0
    for j in range(m):
        row = sigma[j]
        if b2p:
            krow = kdd[j]
            for i in range(m):
                row[i] = lam * row[i] + one_m_lam * krow[i]
            row[j] += one_m_lam * eps
        else:
            for i in range(m):
                row[i] = row[i] / lam
        qj = q[j]
        for i in range(m):
            h[i] += row[i] * qj
    if b2p:
        sq = math.sqrt(lam)
        for o in range(n_out):
            for i in range(m):
                mu_t[o, i] *= sq

    # 2. (second half) predictive mean and variances
    y_hat = work_o[0]
    err = work_o[1]
    for o in range(n_out):
        y_hat[o] = _dot(q, mu_t[o], m)
        err[o] = y[o] - y_hat[o]
    gamma2 = 1.0 + eps - _dot(kt, q, m)
    if gamma2 < 0.0:
        gamma2 = 0.0
    sf2 = gamma2 + _dot(q, h, m)
    if sf2 < 0.0:
        sf2 = 0.0
    sy2 = c + sf2

    # 4. signal power (independent of which basis is kept)
    for o in range(n_out):
        num[o] += lam * err[o] * err[o] / sy2
    den[0] += lam
    for o in range(n_out):
        s02[o] = num[o] / den[0]

    # 3. posterior of the old bases (the same whether or not the new one is kept)
    inv_sy2 = 1.0 / sy2
    for o in range(n_out):
        g = err[o] / sy2
        for i in range(m):
            mu_t[o, i] += g * h[i]
    for i in range(m):
        hi = h[i]
        row = sigma[i]
        for j in range(m):
            row[j] -= inv_sy2 * (hi * h[j])

    if gamma2 < eps:  # 5. x is (numerically) in the span of D: reduced update, new basis dropped
        return m, _REDUCED_GAMMA

    # 3. the new basis, tentatively, in row/column m
    for o in range(n_out):
        mu_t[o, m] = y_hat[o] + (err[o] / sy2) * sf2
    for i in range(m):
        v = h[i] - inv_sy2 * (h[i] * sf2)
        sigma[i, m] = v
        sigma[m, i] = v
        kdd[i, m] = kt[i]
        kdd[m, i] = kt[i]
    sigma[m, m] = sf2 - inv_sy2 * (sf2 * sf2)
    kdd[m, m] = 1.0
    for j in range(d):
        dic_t[j, m] = x[j]
    inv_g = 1.0 / gamma2
    m1 = m + 1

    if m1 <= budget:
        _grow_q(q_inv, m, q, inv_g)
        return m1, _GREW

    # 5. prune: score of Q_aug = [[Q, 0], [0, 0]] + p p^T / gamma2 on mu_aug, without forming Q_aug
    # (so Q stays the old Q, exactly, if the new basis is the one dropped).
    # (Q_aug mu)_i = (Q mu[:m])_i + q_i t / gamma2 for i < m and -t / gamma2 for i = m,
    # with t = q^T mu[:m] - mu[m]; diag(Q_aug) = Q_ii + q_i^2 / gamma2 and 1 / gamma2.
    t = work_o[2]
    for o in range(n_out):
        t[o] = _dot(q, mu_t[o], m) - mu_t[o, m]
    _symm(q_inv, m, mu_t, qmu)
    score = work[3]
    for i in range(m):
        qi = q[i] * inv_g
        acc = 0.0
        for o in range(n_out):
            acc += abs(qmu[o, i] + qi * t[o])
        score[i] = acc / (q_inv[i, i] + inv_g * (q[i] * q[i]))
    acc = 0.0
    for o in range(n_out):
        acc += abs(t[o])  # |-t / gamma2| / (1 / gamma2)
    score[m] = acc
    r = 0
    for i in range(1, m1):
        if score[i] < score[r]:
            r = i
    if r == m:  # reduced update: the new basis goes, Q is the old Q
        return m, _REDUCED_PRUNE

    # Schur downdate of Q_aug removing r, fused with forming Q_aug (one pass over Q):
    # Q_new = Q_aug[keep, keep] - (Q_aug[keep, r] Q_aug[r, keep]) / Q_aug[r, r], the reference's
    # arithmetic ((c_i c_j) / Q_rr is exactly symmetric). Row/column m of Q_aug is written first and
    # q[m] = 0, so Q_aug[i, j] = Q[i, j] + (q_i q_j) / gamma2 holds on the whole (m+1) block.
    for i in range(m):
        q_inv[i, m] = -(inv_g * q[i])
        q_inv[m, i] = -(inv_g * q[i])
    q_inv[m, m] = inv_g
    q[m] = 0.0
    col = work[3]
    qr = q[r]
    for i in range(m1):
        col[i] = q_inv[i, r] + inv_g * (q[i] * qr)
    qrr = col[r]
    for i in range(m1):
        if i == r:
            continue
        ii = i if i < r else i - 1
        ci = col[i]
        qi = q[i]
        row_in = q_inv[i]
        row_out = q_inv[ii]
        for j in range(r):
            row_out[j] = (row_in[j] + inv_g * (qi * q[j])) - (ci * col[j]) / qrr
        for j in range(r + 1, m1):
            row_out[j - 1] = (row_in[j] + inv_g * (qi * q[j])) - (ci * col[j]) / qrr
    _remove_basis(sigma, m1, r)
    _remove_basis(kdd, m1, r)
    _remove_column(dic_t, m1, r)
    _remove_column(mu_t, m1, r)
    return m, _PRUNED_OLD


@njit(cache=True)
def _predict_kernel(dic_t, q_inv, sigma, mu_t, s02, m, xs, inv_2s2, c, eps, mean, var, work):  # pragma: no cover
    """mean = k^T Q mu; var = s02 (c + max(1 + eps + a^T Sigma a - k^T a, 0)) with a = Q k, per row of xs.

    Returns False (and computes nothing) when xs holds a NaN or Inf.
    """
    for n in range(xs.shape[0]):
        if not _all_finite(xs[n]):
            return False
    n_out = mu_t.shape[0]
    k = work[0]
    a = work[1]
    b = work[2]
    for n in range(xs.shape[0]):
        _kernel_vector(dic_t, m, xs[n], inv_2s2, k)
        _symv(q_inv, m, k, a)
        _symv(sigma, m, a, b)
        sf2 = 1.0 + eps + _dot(a, b, m) - _dot(k, a, m)
        if sf2 < 0.0:
            sf2 = 0.0
        for o in range(n_out):
            mean[n, o] = _dot(a, mu_t[o], m)
            var[n, o] = s02[o] * (c + sf2)
    return True


# ---------------------------------------------------------------------------------------------------


class KRLST:
    """KRLST regressor, ``n_outputs`` targets sharing one dictionary (see the module docstring).

    ``update(x_t, y_t)`` trains on sample t; ``predict(X)`` -> (mean, var), each (n, n_outputs), from
    the samples seen so far. ``input_dim`` is fixed by the first update (or given here).
    With ``n_outputs = 1`` this is exactly the reference (KAFBOX) algorithm. Not thread-safe: predict and
    update share scratch buffers, so one thread (the service loop) owns the object.
    """

    def __init__(self, params: KRLSTParams | None = None, n_outputs: int = 1, *,
                 input_dim: int | None = None) -> None:
        """``params`` (None: :class:`KRLSTParams`' defaults, the one place they are written)."""
        params = KRLSTParams() if params is None else params
        if not isinstance(params, KRLSTParams):
            raise ConfigError(f"expected KRLSTParams, got {type(params).__name__}")
        self._configure(params, n_outputs, input_dim)
        self.reset()

    def _configure(self, params: KRLSTParams, n_outputs: int, input_dim: int | None) -> None:
        if isinstance(n_outputs, bool) or not isinstance(n_outputs, int | np.integer) or not n_outputs >= 1:
            raise ConfigError(f"n_outputs must be an integer >= 1, got {n_outputs!r}")
        if input_dim is not None and (
            isinstance(input_dim, bool) or not isinstance(input_dim, int | np.integer) or not input_dim >= 1
        ):
            raise ConfigError(f"input_dim must be None or an integer >= 1, got {input_dim!r}")
        self.params = params
        self.n_outputs = int(n_outputs)
        self._fixed_input_dim = None if input_dim is None else int(input_dim)
        # Plain floats for the compiled kernels.
        self._lam = float(params.forgetting)
        self._c = float(params.regularization)
        self._eps = float(params.jitter)
        self._inv_2s2 = 1.0 / (2.0 * params.length_scale**2)
        self._b2p = params.mode == "b2p"
        self._capacity = params.budget + 1

    def reset(self) -> None:
        """Forget everything: empty dictionary, zeroed buffers of size budget + 1, s02 = 0."""
        cap, n_out = self._capacity, self.n_outputs
        self._input_dim = self._fixed_input_dim
        self._dict_t = np.zeros((self._input_dim or 0, cap))  # the dictionary, transposed
        self._kdd = np.zeros((cap, cap))
        self._q = np.zeros((cap, cap))
        self._sigma = np.zeros((cap, cap))
        self._mu_t = np.zeros((n_out, cap))
        self._num = np.zeros(n_out)
        self._s02 = np.zeros(n_out)
        self._den = np.zeros(1)
        self._m = 0
        self._work = np.zeros((4, cap))
        self._work_o = np.zeros((3, n_out))
        self._qmu = np.zeros((n_out, cap))
        self.n_updates = 0
        self.n_reduced = 0  # updates whose new basis was dropped (gamma2 < eps or lowest score)
        self.n_pruned = 0  # updates that removed an older basis

    # -- properties -----------------------------------------------------------------------------------

    @property
    def dictionary_size(self) -> int:
        """Number m of bases in the dictionary (<= budget)."""
        return self._m

    @property
    def input_dim(self) -> int | None:
        """Input dimension d (None until the first update, unless given at construction)."""
        return self._input_dim

    @property
    def dictionary(self) -> np.ndarray:
        """The bases D, (m, d) (a copy)."""
        return self._dict_t[:, : self._m].T.copy()

    @property
    def s02(self) -> np.ndarray:
        """Signal power estimate per output, (n_outputs,) (a copy)."""
        return self._s02.copy()

    @property
    def mu(self) -> np.ndarray:
        """Posterior mean of f at D, (m, n_outputs) (a copy)."""
        return self._mu_t[:, : self._m].T.copy()

    @property
    def sigma(self) -> np.ndarray:
        """Posterior covariance of f at D (shared by the outputs; unscaled by s02), (m, m) (a copy)."""
        return self._sigma[: self._m, : self._m].copy()

    @property
    def q_inv(self) -> np.ndarray:
        """Q = (K_DD + eps I)^-1, (m, m) (a copy)."""
        return self._q[: self._m, : self._m].copy()

    # -- the two step functions ---------------------------------------------------------------------------

    def update(self, x: np.ndarray, y: np.ndarray | float) -> None:
        """Train on sample t: x_t (d,), y_t (n_outputs,) (a scalar when n_outputs = 1).

        Applies the forgetting of step t, then adds x_t to the dictionary and prunes back to the budget.
        Wrong shape or NaN/Inf -> InputError, model unchanged.
        """
        x = _as_vector(x, "x")
        y = _as_vector(y, "y")
        if y.shape == () and self.n_outputs == 1:
            y = y.reshape(1)
        if y.shape != (self.n_outputs,):
            raise InputError(f"y must have shape ({self.n_outputs},), got {y.shape}")
        if x.ndim != 1 or x.shape[0] == 0:
            raise InputError(f"x must have shape (d,), got {x.shape}")
        dic_t = self._dict_t
        if self._input_dim is None:
            dic_t = np.zeros((x.shape[0], self._capacity))
        elif x.shape[0] != self._input_dim:
            raise InputError(f"x must have shape ({self._input_dim},), got {x.shape}")
        m, code = _update_kernel(
            dic_t, self._kdd, self._q, self._sigma, self._mu_t, self._num, self._s02, self._den,
            x, y, self._m, self.params.budget, self._lam, self._c, self._eps, self._inv_2s2, self._b2p,
            self._work, self._work_o, self._qmu,
        )  # fmt: skip
        if code == _BAD_INPUT:
            raise InputError("x or y contains NaN or Inf")
        if self._input_dim is None:
            self._dict_t, self._input_dim = dic_t, x.shape[0]
        self._m = m
        self.n_updates += 1
        if code in (_REDUCED_GAMMA, _REDUCED_PRUNE):
            self.n_reduced += 1
        elif code == _PRUNED_OLD:
            self.n_pruned += 1

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance at X (n, d) (or (d,) as n = 1), each (n, n_outputs).

        Reads the model as left by the last ``update``. Before any training: mean 0 and the prior
        variance of unit signal power, c + 1 + eps (the reference leaves it undefined).
        """
        xs = _as_vector(x, "X")
        if xs.ndim == 1:
            xs = xs[None, :]
        if xs.ndim != 2 or xs.shape[1] == 0:
            raise InputError(f"X must have shape (n, d) or (d,), got {xs.shape}")
        if self._input_dim is not None and xs.shape[1] != self._input_dim:
            raise InputError(f"X must have {self._input_dim} columns, got shape {xs.shape}")
        n = xs.shape[0]
        if self._m == 0:
            if not np.isfinite(xs).all():
                raise InputError("X contains NaN or Inf")
            return np.zeros((n, self.n_outputs)), np.full((n, self.n_outputs), self._c + 1.0 + self._eps)
        mean = np.empty((n, self.n_outputs))
        var = np.empty((n, self.n_outputs))
        finite = _predict_kernel(
            self._dict_t, self._q, self._sigma, self._mu_t, self._s02, self._m, xs, self._inv_2s2,
            self._c, self._eps, mean, var, self._work,
        )  # fmt: skip
        if not finite:
            raise InputError("X contains NaN or Inf")
        return mean, var

    # -- health and snapshots ---------------------------------------------------------------------------

    def healthy(self) -> bool:
        """True when every state value is finite (and s02 >= 0, den > 0 once trained).

        Run twice a tick by the predictor service, so compiled: one pass over the leading m x m blocks, without
        the temporaries of a numpy sum per block."""
        return bool(_state_healthy(self._dict_t, self._kdd, self._q, self._sigma, self._mu_t, self._num, self._s02,
                                   self._den, self._m))

    def state_dict(self) -> dict[str, Any]:
        """A snapshot: ``params`` (plain dict), ints and numpy arrays (copies) of the trained state."""
        m = self._m
        return {
            "params": to_dict(self.params),
            "n_outputs": self.n_outputs,
            "input_dim": self._input_dim or 0,  # 0: not fixed yet
            "n_updates": self.n_updates,
            "n_reduced": self.n_reduced,
            "n_pruned": self.n_pruned,
            "dictionary": self._dict_t[:, :m].T.copy(),
            "kernel_matrix": self._kdd[:m, :m].copy(),
            "Q": self._q[:m, :m].copy(),
            "Sigma": self._sigma[:m, :m].copy(),
            "mu": self._mu_t[:, :m].T.copy(),
            "num": self._num.copy(),
            "den": float(self._den[0]),
            "s02": self._s02.copy(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> KRLST:
        """Rebuild a model from :meth:`state_dict`; inconsistent shapes or non-finite values -> InputError."""
        try:
            params = state["params"]
            params = params if isinstance(params, KRLSTParams) else build(KRLSTParams, params)
            n_out = int(state["n_outputs"])
            d = int(state["input_dim"])
            arrays = {
                k: np.array(state[k], dtype=np.float64)
                for k in ("dictionary", "kernel_matrix", "Q", "Sigma", "mu", "num", "s02")
            }
            den = float(state["den"])
            counters = [int(state[k]) for k in ("n_updates", "n_reduced", "n_pruned")]
            model = cls(params, n_outputs=n_out, input_dim=d or None)
        except (KeyError, TypeError, ValueError) as exc:  # ConfigError is a ValueError
            raise InputError(f"not a KRLST state dict: {exc}") from exc
        dic = arrays["dictionary"]
        m = dic.shape[0] if dic.ndim == 2 else -1
        expect = {
            "dictionary": (m, d), "kernel_matrix": (m, m), "Q": (m, m), "Sigma": (m, m),
            "mu": (m, n_out), "num": (n_out,), "s02": (n_out,),
        }  # fmt: skip
        for k, shape in expect.items():
            if arrays[k].shape != shape:
                raise InputError(f"state[{k!r}] has shape {arrays[k].shape}, expected {shape}")
            if not np.isfinite(arrays[k]).all():
                raise InputError(f"state[{k!r}] contains NaN or Inf")
        if m > params.budget or (m > 0 and d == 0) or not math.isfinite(den):
            raise InputError(f"inconsistent state: m={m}, budget={params.budget}, input_dim={d}, den={den}")
        model._dict_t[:, :m] = dic.T
        model._kdd[:m, :m] = arrays["kernel_matrix"]
        model._q[:m, :m] = arrays["Q"]
        model._sigma[:m, :m] = arrays["Sigma"]
        model._mu_t[:, :m] = arrays["mu"].T
        model._num[:] = arrays["num"]
        model._s02[:] = arrays["s02"]
        model._den[0] = den
        model._m = m
        model.n_updates, model.n_reduced, model.n_pruned = counters
        return model


_FLOAT64 = np.dtype(np.float64)


def _as_vector(value: object, name: str) -> np.ndarray:
    """C-contiguous, writable float64 (a read-only array is copied: see ``core.linalg`` on numba's cache)."""
    if type(value) is np.ndarray and value.dtype is _FLOAT64:  # what the predictor hands over, as it is
        flags = value.flags
        if flags.c_contiguous and flags.writeable:
            return value
    try:
        arr = np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} is not numeric: {exc}") from exc
    return arr if arr.flags.writeable else arr.copy()
