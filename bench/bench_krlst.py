"""KRLST speed: one predict + one update at budget 80, 6 outputs, inputs of 30 and 54 dimensions.

Baseline: ``bench/krlst_reference.py`` (plain NumPy transcription, K_DD recomputed every step), measured
in the same run on the same data. Both are fed identical smooth inputs (sums of slow sinusoids, like
pose, velocity and command features at 50 Hz) after the dictionary is full. Steps are timed in blocks;
the table gives the best block (as ``timeit`` does: other load on a shared machine only adds time) and
the median block, the speed-up of the best blocks, and the largest difference of the two
implementations' predictions over the timed steps. Targets: >= 5x and < 50 us per step (best block); at d = 30
(the predictor's LDN-3 input) at most 30 us.

Run: ``python -m bench krlst``.
"""

from __future__ import annotations

import time

import numpy as np

from bench.krlst_reference import ReferenceKRLST
from core.predict.krlst import KRLST, KRLSTParams

BUDGET = 80
N_OUTPUTS = 6
DT_S = 0.02
WARMUP = 300  # steps to fill the dictionary (and compile) before timing
BLOCKS = 10
BLOCK_STEPS = 100


def smooth_stream(n: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Inputs (n, d): three sinusoids of 0.05..0.8 Hz per channel plus a little noise, unit variance;
    targets (n, 6): tanh of random projections (a smooth nonlinear map, like a pose change)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT_S
    freq = rng.uniform(0.05, 0.8, (3, d))
    phase = rng.uniform(0, 2 * np.pi, (3, d))
    x = np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(axis=1)
    x += 0.01 * rng.standard_normal(x.shape)
    x = (x - x.mean(axis=0)) / x.std(axis=0)
    w = rng.standard_normal((d, N_OUTPUTS)) / np.sqrt(d)
    return x, np.tanh(x @ w)


def time_model(model, x: np.ndarray, y: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Best and median us per (predict + update) over the timed blocks, and the predictions (mean, var)."""
    for i in range(WARMUP):
        model.predict(x[i])
        model.update(x[i], y[i])
    n = BLOCKS * BLOCK_STEPS
    means = np.empty((n, N_OUTPUTS))
    variances = np.empty((n, N_OUTPUTS))
    per_block = []
    for b in range(BLOCKS):
        t0 = time.perf_counter()
        for j in range(BLOCK_STEPS):
            k = b * BLOCK_STEPS + j
            mean, var = model.predict(x[WARMUP + k])
            model.update(x[WARMUP + k], y[WARMUP + k])
            means[k], variances[k] = mean[0], var[0]
        per_block.append((time.perf_counter() - t0) / BLOCK_STEPS)
    return min(per_block) * 1e6, float(np.median(per_block)) * 1e6, means, variances


def main() -> None:
    params = dict(budget=BUDGET, forgetting=0.999, regularization=1e-2, jitter=1e-6)
    rows = []
    for d in (30, 54):
        x, y = smooth_stream(WARMUP + BLOCKS * BLOCK_STEPS, d, seed=d)
        kw = dict(params, length_scale=float(np.sqrt(d)))
        ref_best, ref_med, ref_mean, ref_var = time_model(ReferenceKRLST(n_outputs=N_OUTPUTS, **kw), x, y)
        model = KRLST(KRLSTParams(**kw), N_OUTPUTS)
        best, med, mean, var = time_model(model, x, y)
        dmean, dvar = np.abs(mean - ref_mean).max(), np.abs(var / ref_var - 1).max()
        rows.append((d, ref_best, ref_med, best, med, dmean, dvar, model))
    print(
        f"KRLST predict + update, budget {BUDGET}, {N_OUTPUTS} outputs; {BLOCKS} blocks of {BLOCK_STEPS} "
        f"steps after {WARMUP} warm-up steps; us per step, best block (median block)"
    )
    print(
        "| d | reference | KRLST | speed-up | max abs diff mean | max rel diff var | updates grew / pruned / reduced |"
    )
    print("|---|---|---|---|---|---|---|")
    ok = True
    for d, ref_best, ref_med, best, med, dmean, dvar, model in rows:
        grew = model.n_updates - model.n_pruned - model.n_reduced
        ratio = ref_best / best
        ok = ok and ratio >= 5 and best < 50
        print(
            f"| {d} | {ref_best:.1f} ({ref_med:.1f}) | {best:.1f} ({med:.1f}) | {ratio:.1f}x | {dmean:.2e} "
            f"| {dvar:.2e} | {grew} / {model.n_pruned} / {model.n_reduced} |"
        )
    print(f"targets (>= 5x and < 50 us per step, best block): {'met' if ok else 'NOT met'}")
    d30 = next(best for d, _rb, _rm, best, *_rest in rows if d == 30)
    print(f"target (d = 30, the predictor's LDN-3 input: at most 30 us per step, best block): "
          f"{'met' if d30 <= 30 else 'NOT met'} ({d30:.1f} us)")


if __name__ == "__main__":
    main()
