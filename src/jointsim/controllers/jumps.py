"""The tool-jump detector: a generalized likelihood ratio (GLR) test on a filter's innovations.

Between the corners of its profile the tool's acceleration is constant; at a corner (the start
and end of a slow-down, a stop) it jumps. A linear filter can only trade how fast it follows a
jump against how much sensor noise it lets through, so the quiet estimator the feedback needs
lags a jump by about a millisecond. The detector (Willsky and Jones' GLR) asks, every sample,
whether the last m innovations of a filter are better explained by a step in the tool's
acceleration m samples ago than by noise:

    e(0) = d, e(j+1) = Ad (I - M C) e(j) + (A_held - Ad) d    the filter's error after the step
    g(j) = W C e(j)                                         its whitened innovations
    a_hat(m) = sum_j g(j) . w(k-m+1+j) / E(m),  E(m) = sum_j |g(j)|^2     the step (rad/s^2)
    lambda(m) = a_hat(m)^2 E(m)                             its likelihood ratio

(d: the tool acceleration's direction in the state; A_held: the model with the acceleration
held, as on the profile's ramps; W: the inverse Cholesky factor of the filter's innovation
covariance, w = W x innovation; 1/sqrt(E(m)) is the standard deviation of a_hat(m)).

The tested filter is a filter of its own (`jump_filter_*` in LQGParams): the same bench with
the acceleration held and little process noise, so that its innovations keep a jump's signature
instead of absorbing it (the estimator's own, with its large disturbance and voltage densities,
sizes a jump only to +-900 rad/s^2 however long it looks; this one to +-620 after 6 samples at
10 kHz and +-150 after 20). A jump is declared where the best m passes `sigma` standard
deviations, is at least `min_jump` (smaller ones, and the look of a 10 % model error, are left to
the linear filters) and m is long enough to size it to `precision` (short windows give wild
sizes from noise, and a wrong correction kicks the loop). Then every filter is corrected by what
the jump did to it, (I - M C) e(m-1) a_hat(m), with its own M and Ad, and what it explains is
taken out of the running correlations with the innovations (`jump_correct`). Only
`first_fraction` of the first estimate is applied; for the next window of samples the same
instant's size is estimated again on every new innovation (linear, no test) and the difference
applied, so that the estimate converges on the jump instead of a second detection chasing a
first one's noise.

Built once per controller (`jump_block`); compiled (`jump_correct`, `jump_predict`), O(window)
multiply-adds a sample.
"""

from __future__ import annotations

import numpy as np

from jointsim.compiled import jit
from jointsim.controllers.observer import (
    EstimatorDesign,
    kalman_correct,
    kalman_form,
    kalman_predict,
)

OUTPUTS = 3
"""The filters' measurements: current, motor angle, transducer torque."""
_HEAD = 5  # window, threshold, min jump, min samples, first fraction


def step_signatures(design: EstimatorDesign, held_Ad: np.ndarray, direction: np.ndarray,
                    window: int) -> tuple[np.ndarray, np.ndarray]:
    """(innovations (window x p), corrections (window x n)) of a filter after a unit step of
    the state along `direction` that then stays (held_Ad: the truth's transition), at 0 ..
    window-1 samples after it; the corrections are the filtered estimate's errors."""
    n = design.Ad.shape[0]
    correcting = np.eye(n) - design.gain @ design.C
    transition = design.Ad @ correcting
    forcing = (held_Ad - design.Ad) @ direction
    error = direction.astype(float).copy()
    innovations, corrections = [], []
    for _ in range(window):
        innovations.append(design.C @ error)
        corrections.append(correcting @ error)
        error = transition @ error + forcing
    return np.array(innovations), np.array(corrections)


def jump_block(tested: EstimatorDesign, estimator: EstimatorDesign, follower: EstimatorDesign,
               held_Ad: np.ndarray, accel_index: int, window: int, sigma: float,
               min_jump_rad_s2: float, precision_rad_s2: float, first_fraction: float
               ) -> np.ndarray:
    """The detector's parameters for `jump_correct` / `jump_predict`: [window, sigma^2,
    min jump, min samples, first fraction, the tested filter's form (`observer.kalman_form`),
    W (p x p), its whitened signatures (window x p), 1/E (window; 0 where E is), the
    signatures' overlaps (window x window, `_overlaps`), its corrections, the estimator's, the
    follower's (window x n each)]. The estimator and the follower are the two other filters fed
    the same measurements and corrected for the same jump. window >= 1 (no detector is the
    block [0], `jump_block_size`)."""
    n = tested.Ad.shape[0]
    direction = np.zeros(n)
    direction[accel_index] = 1.0
    whitening = np.linalg.inv(np.linalg.cholesky(tested.innovation))
    innovations, corrections = step_signatures(tested, held_Ad, direction, window)
    whitened = innovations @ whitening.T
    energies = np.cumsum(np.sum(whitened**2, axis=1))
    overlaps = _overlaps(whitened)
    precise = np.nonzero(energies >= precision_rad_s2**-2)[0]
    min_samples = int(precise[0]) + 1 if precise.size else window + 1
    inverse_energies = np.divide(1.0, energies, out=np.zeros(window), where=energies > 0.0)
    others = [step_signatures(design, held_Ad, direction, window)[1].ravel()
              for design in (estimator, follower)]
    return np.concatenate([[window, sigma**2, min_jump_rad_s2, min_samples, first_fraction],
                           kalman_form(tested), whitening.ravel(), whitened.ravel(),
                           inverse_energies, overlaps.ravel(), corrections.ravel(), *others])


def _overlaps(whitened: np.ndarray) -> np.ndarray:
    """O[m-1, q-1] = sum_{a < min(m, q)} g(m-1-a) . g(q-1-a): how much of a jump's signature at
    q samples back a jump at m samples back explains (O[m-1, m-1] = E(m)). Each entry is the
    one up-left of it plus its a = 0 term, g(m-1) . g(q-1): a running sum down the diagonals
    of the signatures' Gram matrix."""
    gram = whitened @ whitened.T
    table = gram.copy()
    for m in range(1, gram.shape[0]):
        table[m, 1:] += table[m - 1, :-1]
    return table


def jump_memory_size(n: int, window: int) -> int:
    """The detector's state: the tested filter's estimate (n), the samples seen, the age of
    the jump being refined, the correlations of the innovations with the signatures (window)."""
    return n + 2 + window if window else 0


@jit(inline=True)
def _offsets(block: np.ndarray, n: int) -> tuple[int, int, int, int, int, int]:
    """(form, whitening, signatures, inverse energies, overlaps, corrections) offsets in the
    block."""
    window = int(block[0])
    whitening_at = _HEAD + n * n + n + 2 * OUTPUTS * n
    signatures_at = whitening_at + OUTPUTS * OUTPUTS
    energies_at = signatures_at + window * OUTPUTS
    overlaps_at = energies_at + window
    return (_HEAD, whitening_at, signatures_at, energies_at, overlaps_at,
            overlaps_at + window * window)


@jit(inline=True)
def jump_block_size(block_head: float, n: int) -> int:
    """The size of the detector's block from its first element (the window)."""
    window = int(block_head)
    if window == 0:
        return 1
    return (_HEAD + n * n + n + 2 * OUTPUTS * n + OUTPUTS * OUTPUTS
            + window * (OUTPUTS + 1 + window + 3 * n))


@jit(inline=True)
def jump_predict(block: np.ndarray, n: int, memory: np.ndarray, u: float, scratch: np.ndarray
                 ) -> None:
    """The tested filter's prediction with the command u (V); scratch: n elements of working
    space."""
    kalman_predict(block[_HEAD:], n, memory[:n], u, scratch)


@jit(inline=True)
def _apply(block: np.ndarray, n: int, memory: np.ndarray, offsets: tuple, m: int,
           size: float, x: np.ndarray, follower: np.ndarray) -> None:
    """Take a jump of `size` m samples ago out of the correlations (the innovations it
    explains) and put it into the three estimates."""
    _, _, _, _, overlaps_at, corrections_at = offsets
    window = int(block[0])
    correlations = memory[n + 2:]
    for k in range(window):
        correlations[k] -= block[overlaps_at + k * window + m - 1] * size
    at = corrections_at + (m - 1) * n
    stride = window * n
    for i in range(n):
        memory[i] += block[at + i] * size
        x[i] += block[at + stride + i] * size
        follower[i] += block[at + 2 * stride + i] * size


@jit(inline=True)
def jump_correct(block: np.ndarray, n: int, memory: np.ndarray, y: np.ndarray,
                 x: np.ndarray, follower: np.ndarray, scratch: np.ndarray) -> float:
    """Correct the tested filter with y, then either refine the last jump found (while it is
    less than a window old: its size re-estimated on every innovation since, the difference
    applied) or test for a new one; correct the tested filter and the two others (x,
    follower) in place. Returns the correction applied (rad/s^2), else 0; scratch: n (>= p)
    elements of working space.

    memory: [the tested filter's estimate (n), samples seen, the age of the jump being
    refined (0: none), the correlations c(m) = sum_j g(j) . w(k-m+1+j) for m = 1..window].
    A new innovation w makes c(m) = c_before(m-1) + g(m-1) . w, so a sample costs
    O(window), and a jump of size s at m* taken out of the innovations changes every c(m) by
    -s sum_a g(m-1-a) . g(m*-1-a) (the signatures' overlaps, a table of the block)."""
    window = int(block[0])
    threshold, min_jump, min_samples = block[1], block[2], int(block[3])
    offsets = _offsets(block, n)
    form_at, whitening_at, signatures_at, energies_at, _, _ = offsets
    innovation = kalman_correct(block[form_at:whitening_at], n, OUTPUTS, memory[:n], y, scratch)
    seen_at, refined_at = n, n + 1
    correlations = memory[n + 2:]
    W = block[whitening_at:whitening_at + OUTPUTS * OUTPUTS]  # lower triangular
    w0 = W[0] * innovation[0]
    w1 = W[3] * innovation[0] + W[4] * innovation[1]
    w2 = W[6] * innovation[0] + W[7] * innovation[1] + W[8] * innovation[2]
    for m in range(window, 0, -1):
        at = signatures_at + (m - 1) * OUTPUTS
        value = block[at] * w0 + block[at + 1] * w1 + block[at + 2] * w2
        correlations[m - 1] = value + (correlations[m - 2] if m > 1 else 0.0)
    seen = min(int(memory[seen_at]) + 1, window)
    memory[seen_at] = seen
    age = int(memory[refined_at])
    if 0 < age < window:  # refining: a linear estimate of a known instant, no test
        age += 1
        memory[refined_at] = age if age < window else 0
        size = correlations[age - 1] * block[energies_at + age - 1]
        _apply(block, n, memory, offsets, age, size, x, follower)
        return size
    memory[refined_at] = 0
    best, best_m, best_size = 0.0, 0, 0.0
    for m in range(max(min_samples, 1), seen + 1):
        # (inverse energies: 0 where a jump does not reach the sensors yet, at m = 1)
        size = correlations[m - 1] * block[energies_at + m - 1]
        ratio = size * correlations[m - 1]
        if ratio > best:
            best, best_m, best_size = ratio, m, size
    if best < threshold or abs(best_size) < min_jump:
        return 0.0
    # The first estimate rests on the fewest innovations; the refinement adds the rest.
    applied = best_size * block[4]
    _apply(block, n, memory, offsets, best_m, applied, x, follower)
    memory[refined_at] = best_m
    return applied
