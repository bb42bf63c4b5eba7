"""Scaling laws and their robust fits (numpy + scipy).

Each law is a function of log-parameters so that L-BFGS-B works on O(1) numbers, fitted in log
space: minimise sum_i Huber_delta(log L_hat(x_i) - log L_i) with delta = 1e-3 (Hoffmann et al. 2022),
from a grid of initialisations, keeping the best converged run.

Laws (N parameters, D training samples, L loss):
- "L_N":  L = (Nc / N)^alpha            [+ E with an offset]
- "L_D":  L = (Dc / D)^alpha            [+ E]
- "kaplan":      L = [(Nc / N)^(alpha_N / alpha_D) + Dc / D]^alpha_D     (Kaplan et al. 2020, eq. 1.5)
- "chinchilla":  L = E + A / N^alpha + B / D^beta                        (Hoffmann et al. 2022)
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit, logsumexp, softmax
from threadpoolctl import threadpool_limits

HUBER_DELTA = 1e-3


@dataclasses.dataclass(frozen=True)
class Law:
    name: str
    params: tuple[str, ...]  # the fitted parameters, in the order of `theta`
    # (theta, logN, logD) -> log L
    log_pred: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
    natural: Callable[[np.ndarray], dict[str, float]]  # theta -> reported parameter values
    inits: Callable[[np.ndarray, np.ndarray, np.ndarray], list[np.ndarray]]  # grid of starts
    bounds: tuple[tuple[float | None, float | None], ...]
    # (theta, logN, logD) -> d log L / d theta, [len(theta), n]: L-BFGS-B gets exact gradients
    # (finite differences cost len(theta) + 1 evaluations per step and stall near the optimum)
    jac: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _single(var: str, offset: bool) -> Law:
    """L = (Xc / X)^alpha [+ E]; theta = (log Xc, alpha[, log E])."""

    def x_of(logN, logD):
        return logN if var == "N" else logD

    def log_pred(theta, logN, logD):
        power = theta[1] * (theta[0] - x_of(logN, logD))
        if not offset:
            return power
        return np.logaddexp(power, theta[2])

    def jac(theta, logN, logD):
        lever = theta[0] - x_of(logN, logD)
        d_power = [np.full_like(lever, theta[1]), lever]  # d power / d (log Xc, alpha)
        if not offset:
            return np.stack(d_power)
        w = expit(theta[1] * lever - theta[2])  # the power term's share of L
        return np.stack([w * d_power[0], w * d_power[1], 1.0 - w])

    def natural(theta):
        out = {
            f"{var}c": float(np.exp(min(theta[0], 700.0))) if theta[0] < 700 else float("inf"),
            f"log10_{var}c": float(theta[0] / np.log(10)),
            "alpha": float(theta[1]),
        }
        if offset:
            out["E"] = float(np.exp(theta[2]))
        return out

    def inits(logN, logD, logL):
        x = x_of(logN, logD)
        starts = []
        for alpha in (0.03, 0.1, 0.3, 1.0):
            for e_frac in (0.1, 0.5, 0.9) if offset else (None,):
                if offset:
                    logE = np.log(e_frac) + logL.min()
                    resid = np.log(np.maximum(np.exp(logL) - np.exp(logE), 1e-12))
                else:
                    resid = logL
                logXc = float(np.median(x + resid / alpha))
                starts.append(np.array([logXc, alpha] + ([logE] if offset else [])))
        return starts

    params = (f"{var}c", "alpha") + (("E",) if offset else ())
    bounds = ((None, None), (1e-4, 5.0)) + (((None, None),) if offset else ())
    return Law(f"L_{var}" + ("+E" if offset else ""), params, log_pred, natural, inits, bounds, jac)


def _kaplan() -> Law:
    """theta = (log Nc, log Dc, alpha_N, alpha_D)."""

    def log_pred(theta, logN, logD):
        lNc, lDc, aN, aD = theta
        return aD * np.logaddexp((aN / aD) * (lNc - logN), lDc - logD)

    def jac(theta, logN, logD):
        lNc, lDc, aN, aD = theta
        u, v = (aN / aD) * (lNc - logN), lDc - logD
        w = expit(u - v)  # the N term's share inside the bracket
        return np.stack([aN * w, aD * (1.0 - w), w * (lNc - logN), np.logaddexp(u, v) - w * u])

    def natural(theta):
        return {
            "Nc": float(np.exp(theta[0])) if theta[0] < 700 else float("inf"),
            "Dc": float(np.exp(theta[1])) if theta[1] < 700 else float("inf"),
            "log10_Nc": float(theta[0] / np.log(10)),
            "log10_Dc": float(theta[1] / np.log(10)),
            "alpha_N": float(theta[2]),
            "alpha_D": float(theta[3]),
        }

    def inits(logN, logD, logL):
        starts = []
        for aN, aD in itertools.product((0.05, 0.2, 0.8), (0.05, 0.2, 0.8)):
            lNc = float(np.median(logN + logL / aN))
            lDc = float(np.median(logD + logL / aD))
            starts.append(np.array([lNc, lDc, aN, aD]))
        return starts

    return Law(
        "kaplan",
        ("Nc", "Dc", "alpha_N", "alpha_D"),
        log_pred,
        natural,
        inits,
        ((None, None), (None, None), (1e-4, 5.0), (1e-4, 5.0)),
        jac,
    )


def _chinchilla() -> Law:
    """theta = (log E, log A, log B, alpha, beta); log L = logsumexp(log E, log A - alpha log N,
    log B - beta log D), as Hoffmann et al. fit it."""

    def log_pred(theta, logN, logD):
        e, a, b, alpha, beta = theta
        terms = np.stack(np.broadcast_arrays(e, a - alpha * logN, b - beta * logD), axis=0)
        return logsumexp(terms, axis=0)

    def jac(theta, logN, logD):
        e, a, b, alpha, beta = theta
        terms = np.stack(np.broadcast_arrays(e, a - alpha * logN, b - beta * logD), axis=0)
        p = softmax(terms, axis=0)  # each term's share of L
        return np.stack([p[0], p[1], p[2], -p[1] * logN, -p[2] * logD])

    def natural(theta):
        return {
            "E": float(np.exp(theta[0])),
            "A": float(np.exp(theta[1])),
            "B": float(np.exp(theta[2])),
            "alpha": float(theta[3]),
            "beta": float(theta[4]),
        }

    def inits(logN, logD, logL):
        starts = []
        for alpha, beta, e_frac in itertools.product((0.1, 0.4, 1.0), (0.1, 0.4, 1.0), (0.1, 0.7)):
            e = np.log(e_frac) + logL.min()
            a = float(np.median(logL + alpha * logN))
            b = float(np.median(logL + beta * logD))
            starts.append(np.array([e, a, b, alpha, beta]))
        return starts

    return Law(
        "chinchilla",
        ("E", "A", "B", "alpha", "beta"),
        log_pred,
        natural,
        inits,
        ((None, None), (None, None), (None, None), (1e-4, 5.0), (1e-4, 5.0)),
        jac,
    )


def law(name: str, offset: bool = False) -> Law:
    """ "L_N" | "L_D" (optionally with an irreducible E) | "kaplan" | "chinchilla"."""
    if name in ("L_N", "L_D"):
        return _single(name[-1], offset)
    if name == "kaplan":
        return _kaplan()
    if name == "chinchilla":
        return _chinchilla()
    raise ValueError(f"unknown law {name!r}; choose L_N, L_D, kaplan or chinchilla")


def huber(r: np.ndarray, delta: float = HUBER_DELTA) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= delta, 0.5 * r**2, delta * (a - 0.5 * delta))


_ONE_THREAD_DEPTH = 0


@contextlib.contextmanager
def one_blas_thread():
    """BLAS on one thread, entered once however deeply nested. L-BFGS-B's vectors have a handful
    of entries: a multi-threaded BLAS spends 10x the fit's time waking its threads (measured: 40
    bootstrap fits of L_N, 5.5 s -> 0.5 s on one thread), and entering threadpool_limits costs
    2 ms, a third of a fit, so a loop of fits enters it once around the loop."""
    global _ONE_THREAD_DEPTH
    if _ONE_THREAD_DEPTH:
        yield
        return
    _ONE_THREAD_DEPTH += 1
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        _ONE_THREAD_DEPTH -= 1


@dataclasses.dataclass
class Fit:
    theta: np.ndarray
    objective: float
    converged: bool


def fit(
    lw: Law,
    logN: np.ndarray,
    logD: np.ndarray,
    logL: np.ndarray,
    starts: list[np.ndarray] | None = None,
    check: bool = True,
) -> Fit:
    """The best L-BFGS-B fit over the starts (default: the law's grid). The objective is the mean
    Huber loss divided by delta^2, so its scale is O(1) whatever delta and L-BFGS-B's relative
    tolerance does not stop it early; `converged`: a restart from the optimum finds nothing lower."""
    if len(logL) < len(lw.params):
        raise ValueError(
            f"{len(logL)} points cannot fit the {len(lw.params)} parameters of {lw.name} ({', '.join(lw.params)})"
        )
    scale = 1.0 / (len(logL) * HUBER_DELTA**2)

    def objective(theta):
        r = lw.log_pred(theta, logN, logD) - logL
        grad = lw.jac(theta, logN, logD) @ np.clip(r, -HUBER_DELTA, HUBER_DELTA)  # Huber'(r)
        return float(huber(r).sum() * scale), grad * scale

    def run(start):
        return minimize(
            objective,
            start,
            jac=True,
            method="L-BFGS-B",
            bounds=lw.bounds,
            options={"maxiter": 5000, "ftol": 1e-14, "gtol": 1e-10},
        )

    with one_blas_thread():
        best = min(
            (run(s) for s in (starts if starts is not None else lw.inits(logN, logD, logL))),
            key=lambda r: r.fun,
        )
        if not check:
            return Fit(np.asarray(best.x), float(best.fun), bool(best.success))
        # convergence check: a restart from the optimum must not find anything lower
        again = run(best.x)
    converged = bool(best.fun - again.fun <= 1e-8 * max(1.0, abs(best.fun)))
    if again.fun < best.fun:
        best = again
    return Fit(np.asarray(best.x), float(best.fun), converged)
