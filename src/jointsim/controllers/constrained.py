"""The LQ law with the voltage limit as a constraint: a box-constrained quadratic program over
the next few feedback voltages, solved where the plain law's plan would leave the supply.

The LQ gain minimises the infinite-horizon cost sum x'Qx + du'R du of its problem
(`lqg.LQProblem`: the tracking errors, the torque integral and the previous feedback voltage as
state, the change of the feedback voltage as input). Over a horizon of N samples with the
Riccati solution P as the cost of what is left, the same cost is

    J(U) = sum_{j<N} (x_j'Q x_j + du_j'R du_j) + x_N'P x_N,   U = [u_0 .. u_{N-1}],

a quadratic in the feedback voltages U (du_j = u_j - u_{j-1}, u_{-1} the previous one), and its
unconstrained minimum is the LQ law's own plan, U* = G x_0 (its first voltage the law's). The
drive can deliver only |v_ff + u_j| <= v_limit. Where U* keeps to that, the law runs as it is;
where it does not, clamping its first voltage is not the best the limit allows: a heavy rotor
braking at -300 V with its back-emf at +200 V can come back by 100 V only, so the plain law
brakes too long and overshoots. Then

    minimise 1/2 U'HU + U'F x_0   subject to  -v_limit - v_ff <= u_j <= v_limit - v_ff

(H = hessian, F x_0 = gradient at U = 0; the feedforward voltage taken as constant over the
horizon) is solved by a primal active-set method (`box_qp`) and its first voltage applied; the
rest of the plan is made again next sample. Built once per controller (`constrained_block`);
compiled, O(N^3) a constrained sample, O(N) an unconstrained one.
"""

from __future__ import annotations

import numpy as np

from jointsim.compiled import jit


def condensed_qp(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray,
                 previous_index: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, F) of J(U) = U'HU + 2 U'F x_0 + const for x(k+1) = A x + B du (one input), the
    previous feedback voltage being state `previous_index` (so du_0 = u_0 - x_0[previous])."""
    m = A.shape[0]
    difference = np.eye(steps) - np.eye(steps, k=-1)  # du = difference @ U - picks x_0
    picks = np.zeros((steps, m))
    picks[0, previous_index] = 1.0
    state_of_x0, state_of_du = np.eye(m), np.zeros((m, steps))
    H = float(R[0, 0]) * difference.T @ difference
    F = -float(R[0, 0]) * difference.T @ picks
    for j in range(steps):
        state_of_du = A @ state_of_du
        state_of_du[:, j] += B[:, 0]
        state_of_x0 = A @ state_of_x0
        of_x0 = state_of_x0 - state_of_du @ picks
        of_u = state_of_du @ difference
        weight = P if j == steps - 1 else Q
        H += of_u.T @ weight @ of_u
        F += of_u.T @ weight @ of_x0
    return 0.5 * (H + H.T), F


def constrained_block(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                      P: np.ndarray, previous_index: int, order: tuple[int, ...],
                      steps: int) -> np.ndarray:
    """The kernel's block: [N, G (N x m), H (N x N), F (N x m)], G = -H^-1 F the unconstrained
    plan, the columns of G and F in the kernel's state order `order`; [0] for N = 0."""
    if steps == 0:
        return np.zeros(1)
    H, F = condensed_qp(A, B, Q, R, P, previous_index, steps)
    G = -np.linalg.solve(H, F)
    columns = list(order)
    return np.concatenate([[steps], G[:, columns].ravel(), H.ravel(), F[:, columns].ravel()])


@jit()
def planned_voltage(block: np.ndarray, x: np.ndarray, low: float, high: float) -> float:
    """The first feedback voltage of the best plan within [low, high] for the state x (kernel
    order); the LQ law's own where its plan keeps within, nan then (the caller's law, same
    value, so that an unconstrained sample is the plain law bit for bit)."""
    steps, m = int(block[0]), x.shape[0]
    G = block[1:1 + steps * m].reshape(steps, m)
    plan = G @ x
    if np.all(plan >= low) and np.all(plan <= high):
        return np.nan
    H_at = 1 + steps * m
    H = block[H_at:H_at + steps * steps].reshape(steps, steps)
    F = block[H_at + steps * steps:H_at + steps * steps + steps * m].reshape(steps, m)
    box_qp(H, F @ x, low, high, plan)
    return plan[0]


@jit()
def box_qp(H: np.ndarray, g: np.ndarray, low: float, high: float, U: np.ndarray) -> None:
    """Minimise 1/2 U'HU + g'U over low <= U_j <= high (H positive definite), in place; U holds
    the unconstrained minimum on entry. Primal active set: from the clipped minimum, solve on
    the free variables, step until a bound blocks (it joins the active set), and on a face's
    minimum release the active variable whose multiplier has the wrong sign."""
    n = U.shape[0]
    bound = np.zeros(n)  # -1 at low, +1 at high, 0 free
    for i in range(n):
        if U[i] <= low:
            U[i], bound[i] = low, -1.0
        elif U[i] >= high:
            U[i], bound[i] = high, 1.0
    scale = 1.0 + np.max(np.abs(g))
    for _ in range(4 * n + 10):
        free = np.nonzero(bound == 0.0)[0]
        if free.size:
            fixed = np.nonzero(bound != 0.0)[0]
            rhs = -g[free] - H[free][:, fixed] @ U[fixed]
            target = np.linalg.solve(H[free][:, free], rhs)
            step, blocking = 1.0, -1
            for k in range(free.size):
                i, d = free[k], target[k] - U[free[k]]
                if target[k] < low and d < 0.0 and (low - U[i]) / d < step:
                    step, blocking = (low - U[i]) / d, k
                elif target[k] > high and d > 0.0 and (high - U[i]) / d < step:
                    step, blocking = (high - U[i]) / d, k
            for k in range(free.size):
                U[free[k]] += step * (target[k] - U[free[k]])
            if blocking >= 0:
                i = free[blocking]
                U[i] = low if target[blocking] < low else high
                bound[i] = -1.0 if U[i] == low else 1.0
                continue
        gradient = H @ U + g
        worst, release = 1e-12 * scale, -1
        for i in range(n):
            wrong = gradient[i] * bound[i]  # > 0: the variable wants to leave its bound
            if wrong > worst:
                worst, release = wrong, i
        if release < 0:
            return
        bound[release] = 0.0
