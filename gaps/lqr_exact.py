"""Exact expected return of a linear Gaussian policy on `LQR`, and the best such policy.

Used as ground truth for the Monte Carlo estimators: with a_t = K s_t + sigma eps_t the
state stays an affine image of s0 plus Gaussian noise, so its mean and covariance obey
closed recursions and J needs no sampling.
"""

from __future__ import annotations

import numpy as np

from gaps.envs import LQR


class NotComputable(ValueError):
    """J does not fit in float64 (e.g. a sigma so large that the state's variance overflows)."""


def _as_gain(env: LQR, K) -> np.ndarray:
    """Accept K as (dA, dS) or flat, so the optimizer's flat vector can be passed directly."""
    K = np.asarray(K, dtype=float)
    shape = (env.action_dim, env.state_dim)
    if K.size != shape[0] * shape[1]:
        raise ValueError(f"K has {K.size} entries, expected shape {shape}")
    return K.reshape(shape)


def expected_return(env: LQR, K, sigma: float, horizon: int, gamma: float, offset=None) -> float:
    """Exact J = sum_{t<H} gamma^t E[r_t], from the propagated state mean m_t and covariance S_t.

    The policy is a_t = K s_t + offset + sigma eps_t (offset: (dA,), default 0; K = 0 with an
    offset is a one-region GAPS policy, a constant Gaussian action). Rewards are on the state
    before the transition, matching `LQR.step`.
    """
    K = _as_gain(env, K)
    k0 = np.zeros(env.action_dim) if offset is None else np.asarray(offset, dtype=float).reshape(env.action_dim)
    F = env.A + env.B @ K
    try:
        variance = sigma**2
    except OverflowError:  # (Python's float raises where numpy's gives inf)
        raise NotComputable(f"not computable in float64 (sigma {sigma:g}: its square overflows)") from None
    noise = variance * env.B @ env.B.T
    action_noise = variance * np.trace(env.R)
    m, S = env.s0_mean.astype(float), env.s0_cov.astype(float)
    J = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(horizon):
            a = K @ m + k0
            r = -(np.trace(env.Q @ S) + m @ env.Q @ m) - (np.trace(env.R @ K @ S @ K.T) + a @ env.R @ a) - action_noise
            J += gamma**t * r
            m, S = F @ m + env.B @ k0, F @ S @ F.T + noise
    return _finite(float(J), sigma, horizon)


def _finite(J: float, sigma: float, horizon: int) -> float:
    if not np.isfinite(J):
        raise NotComputable(f"not computable in float64 (sigma {sigma:g}, horizon {horizon}: it overflows)")
    return J


def expected_return_grad_offset(env: LQR, K, offset, sigma: float, horizon: int, gamma: float) -> np.ndarray:
    """Analytic dJ/d offset, shape (dA,), of `expected_return` with a_t = K s_t + offset + sigma eps_t.

    Only the state mean depends on the offset: m_{t+1} = F m_t + B k0, so dm_t/dk0 = G_t with
    G_0 = 0, G_{t+1} = F G_t + B, and the action mean K m_t + k0 has derivative K G_t + I:
    dJ/dk0 = -sum_t gamma^t 2 [G_t' Q m_t + (K G_t + I)' R (K m_t + k0)].
    """
    K = _as_gain(env, K)
    k0 = np.asarray(offset, dtype=float).reshape(env.action_dim)
    F = env.A + env.B @ K
    eye = np.eye(env.action_dim)
    m = env.s0_mean.astype(float)
    G = np.zeros((env.state_dim, env.action_dim))
    grad = np.zeros(env.action_dim)
    for t in range(horizon):
        grad -= gamma**t * 2.0 * (G.T @ env.Q @ m + (K @ G + eye).T @ env.R @ (K @ m + k0))
        m, G = F @ m + env.B @ k0, F @ G + env.B
    return grad


def expected_return_grad(env: LQR, K, sigma: float, horizon: int, gamma: float) -> np.ndarray:
    """Analytic dJ/dK, shape (dA, dS), by a backward (adjoint) pass, for an accurate optimizer.

    With second moments P_t = S_t + m_t m_t' (P_{t+1} = F P_t F' + sigma^2 BB') and
    M = Q + K'RK, J = -sum_t gamma^t (tr(M P_t) + sigma^2 tr R). The adjoint
    L_t = gamma^t M + F' L_{t+1} F gives dJ/dK = -sum_t 2 (gamma^t R K + B' L_{t+1} F) P_t.
    """
    K = _as_gain(env, K)
    F = env.A + env.B @ K
    M = env.Q + K.T @ env.R @ K
    noise = sigma**2 * env.B @ env.B.T
    m = env.s0_mean.astype(float)
    P = [env.s0_cov.astype(float) + np.outer(m, m)]
    for _ in range(horizon - 1):
        P.append(F @ P[-1] @ F.T + noise)
    grad = np.zeros_like(K)
    L_next = np.zeros_like(M)  # L_{t+1}; zero past the horizon
    for t in reversed(range(horizon)):
        grad -= 2.0 * (gamma**t * env.R @ K + env.B.T @ L_next @ F) @ P[t]
        L_next = gamma**t * M + F.T @ L_next @ F
    return grad


def best_linear_policy(env: LQR, sigma: float, horizon: int, gamma: float) -> tuple[np.ndarray, float]:
    """The gain K* maximizing `expected_return` and J(K*): the optimum a linear policy can reach.

    BFGS from K = 0 with the analytic gradient and a backtracking (Armijo) line search, until
    the largest gradient entry is below 1e-10; J is smooth in K, so this converges to ~1e-12.
    (Written out in numpy: the `gaps train` summary on LQR calls it, and importing
    scipy.optimize costs more than the whole summary takes.)
    """
    shape = (env.action_dim, env.state_dim)

    def value(k: np.ndarray) -> float:  # (-inf where J overflows: the line search steps back from there)
        try:
            return expected_return(env, k, sigma, horizon, gamma)
        except NotComputable:
            return -np.inf

    def slope(k: np.ndarray) -> np.ndarray:
        return expected_return_grad(env, k, sigma, horizon, gamma).ravel()

    expected_return(env, np.zeros(shape), sigma, horizon, gamma)  # NotComputable where even K = 0 overflows
    with np.errstate(over="ignore", invalid="ignore"):
        K, J = _bfgs(value, slope, shape)
    return K, _finite(J, sigma, horizon)


def _bfgs(value, slope, shape) -> tuple[np.ndarray, float]:
    k = np.zeros(shape[0] * shape[1])
    J, g = value(k), slope(k)
    inverse = np.eye(len(k))  # approximates the inverse of -Hessian(J), positive definite
    for iteration in range(10_000):
        if np.abs(g).max() <= 1e-10:
            break
        step = inverse @ g
        if g @ step <= 0:  # not an ascent direction: restart from the gradient
            inverse = np.eye(len(k))
            step = g
        t = 1.0
        noise = 64 * np.finfo(float).eps * abs(J)  # J's rounding: near K*, gains are smaller
        while value(k + t * step) < J + 1e-4 * t * (g @ step) - noise and t > 1e-16:
            t /= 2
        if t <= 1e-16 or not np.any(k + t * step != k):
            break  # no representable improvement left
        k_new = k + t * step
        g_new = slope(k_new)
        s, y = k_new - k, g - g_new  # y: change of the gradient of -J
        sy = s @ y
        if sy > 0:
            if iteration == 0:
                inverse *= sy / (y @ y)
            rho = 1.0 / sy
            v = np.eye(len(k)) - rho * np.outer(s, y)
            inverse = v @ inverse @ v.T + rho * np.outer(s, s)
        k, g, J = k_new, g_new, value(k_new)
    K = k.reshape(shape)
    return K, value(K)
