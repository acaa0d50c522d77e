"""The factors the graph back-ends build a walk from, on gtsam: the node symbols, the GNSS
and one-sided range errors (custom factors with their Jacobians), PDR between nodes, the map's
conditioning, Gauss–Markov chains and priors, and the small Gauss–Newton solve the map check
uses. :mod:`fieldnav.estimators.graph` puts them together."""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.orientation import wrap

X = lambda k: gtsam.symbol("x", k)  # noqa: E731 - step nodes
G = lambda k: gtsam.symbol("g", k)  # noqa: E731 - correlated GNSS error at node k
L = lambda j: gtsam.symbol("l", j)  # noqa: E731 - anchors
S = lambda k: gtsam.symbol("s", k)  # noqa: E731 - step-length scale at node k




def gnss_error(z: np.ndarray):
    """Custom factor error p + g − z on (Pose2, Point2), with its Jacobians."""

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        pose = v.atPose2(this.keys()[0])
        g = v.atPoint2(this.keys()[1])
        err = np.array([pose.x() + g[0] - z[0], pose.y() + g[1] - z[1]])
        if H is not None:
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            H[0] = np.array([[c, -s, 0.0], [s, c, 0.0]])
            H[1] = np.eye(2)
        return err

    return error


def range_bound_error(r: float):
    """Custom factor on (Pose2, anchor Point2): how much farther the anchor is than the range
    ``r`` allows, zero when nearer — a range through the allowed building's envelope bounds the
    distance from above only (:meth:`FusedEstimator.outside`)."""

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        pose = v.atPose2(this.keys()[0])
        anchor = v.atPoint2(this.keys()[1])
        de, dn = pose.x() - anchor[0], pose.y() - anchor[1]
        d = max(math.hypot(de, dn), 1e-3)
        over = d - r
        if H is not None:
            ue, un = (de / d, dn / d) if over > 0.0 else (0.0, 0.0)
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            H[0] = np.array([[ue * c + un * s, -ue * s + un * c, 0.0]])
            H[1] = np.array([[-ue, -un]])
        return np.array([max(over, 0.0)])

    return error


def range_split_error(r: float, excess: float, ratio: float):
    """Custom factor on (Pose2, anchor Point2) for a horizontal range ``r`` through a wall, in
    units of its long-side sigma: a wall makes a range long, never short. Longer than the
    distance by more than the ``excess`` the wall is expected to add, the rest is the error;
    shorter, the shortfall times ``ratio`` (long-side over short-side sigma); in between, none
    (the split normal of :func:`fieldnav.sensing.uwb.robust_range_update`)."""

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        pose = v.atPose2(this.keys()[0])
        anchor = v.atPoint2(this.keys()[1])
        de, dn = pose.x() - anchor[0], pose.y() - anchor[1]
        d = max(math.hypot(de, dn), 1e-3)
        gain = ratio if d > r else (1.0 if d < r - excess else 0.0)
        err = (d - r) * ratio if d > r else min(d - r + excess, 0.0)
        if H is not None:
            ue, un = gain * de / d, gain * dn / d
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            H[0] = np.array([[ue * c + un * s, -ue * s + un * c, 0.0]])
            H[1] = np.array([[-ue, -un]])
        return np.array([err])

    return error


def map_factor(mc: MapConstraint, key: int, x: float, y: float, cov: np.ndarray, sigma: float) -> gtsam.CustomFactor | None:
    """Feasibility penalty for a pose inside a forbidden building: a hinge on the half-plane
    a·p ≥ b of the façade it most probably lies outside of (``MapConstraint.constraint_for``).

    One-sided and one-dimensional: it pushes the node across the façade and says nothing along
    it, nor once the node is outside. (A 2-D prior on the nearest boundary point, as before,
    pinned the node along the façade too, to ±σ: the covariance collapsed, every later fix
    looked like an outlier, and GNSS-only walks ran away.)
    """
    con = mc.constraint_for(x, y, cov)
    if con is None:
        return None
    a, b = (float(con[0][0]), float(con[0][1])), float(con[1])

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        pose = v.atPose2(this.keys()[0])
        gap = b - (a[0] * pose.x() + a[1] * pose.y())
        active = gap > 0.0
        if H is not None:
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            # ∂(a·p)/∂δ(x, y) = aᵀR(θ) in gtsam's body-frame tangent
            H[0] = np.array([[-(a[0] * c + a[1] * s), -(-a[0] * s + a[1] * c), 0.0]]) if active else np.zeros((1, 3))
        return np.array([gap if active else 0.0])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key], error)


def conditioning_factor(key: int, mu: np.ndarray, P: np.ndarray, m: np.ndarray, C: np.ndarray) -> gtsam.CustomFactor | None:
    """The Gaussian factor that turns a node's marginal N(mu, P) into N(m, C): information
    Λ = C⁻¹ − P⁻¹ (its positive part) about the point z with Λ(z − mu) = C⁻¹(m − mu)."""
    Pi, Ci = np.linalg.inv(P), np.linalg.inv(C)
    w, V = np.linalg.eigh(0.5 * ((Ci - Pi) + (Ci - Pi).T))
    keep = w > 1e-6 * max(float(np.max(np.abs(w))), 1e-12)
    if not keep.any():
        return None
    w, V = w[keep], V[:, keep]
    z = mu + V @ ((V.T @ (Ci @ (m - mu))) / w)
    W = np.sqrt(w)[:, None] * V.T  # (k, 2): the whitened residual is W (p − z)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        pose = v.atPose2(this.keys()[0])
        r = W @ (np.array([pose.x(), pose.y()]) - z)
        if H is not None:
            c, s = math.cos(pose.theta()), math.sin(pose.theta())
            H[0] = np.hstack([W @ np.array([[c, -s], [s, c]]), np.zeros((len(w), 1))])
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(w)), [key], error)


def pdr_factor(k0: int, k1: int, ks: int, length: float, dth: float, noise,
                rows: slice = slice(0, 3)) -> gtsam.CustomFactor:
    """A step: x1 relative to x0 is (s·L·cos Δθ, s·L·sin Δθ, Δθ), with the scale s a variable;
    ``rows`` picks which of the three this factor holds (see ``GraphBackend._add_step``).

    Analytic Jacobians in gtsam's Pose2 tangent convention (body-frame translation, then
    rotation): d = R(θ0)ᵀ(p1 − p0), ∂d/∂δp0 = −I, ∂d/∂δθ0 = (d_y, −d_x), ∂d/∂δp1 = R(θ1 − θ0).
    """
    cdt, sdt = math.cos(dth), math.sin(dth)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        p0, p1 = v.atPose2(this.keys()[0]), v.atPose2(this.keys()[1])
        sc = v.atDouble(this.keys()[2])
        c0, s0 = math.cos(p0.theta()), math.sin(p0.theta())
        vx, vy = p1.x() - p0.x(), p1.y() - p0.y()
        dx, dy = c0 * vx + s0 * vy, -s0 * vx + c0 * vy
        rel = wrap(p1.theta() - p0.theta())
        err = np.array([dx - sc * length * cdt, dy - sc * length * sdt, wrap(rel - dth)])
        if H is not None:
            cr, sr = math.cos(rel), math.sin(rel)
            H[0] = np.array([[-1.0, 0.0, dy], [0.0, -1.0, -dx], [0.0, 0.0, -1.0]])[rows]
            H[1] = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])[rows]
            H[2] = np.array([[-length * cdt], [-length * sdt], [0.0]])[rows]
        return err[rows]

    return gtsam.CustomFactor(noise, [k0, k1, ks], error)


def gauss_newton(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, ordering: gtsam.Ordering,
                 iterations: int = 30, tol: float = 1e-5) -> gtsam.Values:
    """Gauss–Newton with step halving, driven from Python.

    gtsam's own optimisers linearise on worker threads, and with Python custom factors every
    thread then waits for the interpreter lock: measured here, 1.7 s an iteration instead of
    50 ms for the same linearise-and-solve done from Python.
    """
    err = graph.error(values)
    for _ in range(iterations):
        delta = graph.linearize(values).optimize(ordering)
        step = 1.0
        while step > 1e-3:
            trial = values.retract(delta.scale(step)) if step != 1.0 else values.retract(delta)
            new_err = graph.error(trial)
            if new_err <= err:
                break
            step *= 0.5
        else:
            return values
        converged = (err - new_err) <= tol * max(err, 1e-9)
        values, err = trial, new_err
        if converged:
            break
    return values


def node_prior(values: gtsam.Values, pose: int, g: int, s: int, cov: np.ndarray) -> gtsam.LinearContainerFactor:
    """A Gaussian prior on a node's pose (3, tangent space), GNSS error (2) and step scale (1) at
    once, cross-covariances kept: the whitened Jacobian R (RᵀR = cov⁻¹) split by variable,
    linearised at ``values``, where a marginal covariance is expressed too."""
    info = np.linalg.inv(0.5 * (cov + cov.T))
    r = np.linalg.cholesky(0.5 * (info + info.T)).T
    jac = gtsam.JacobianFactor(pose, r[:, :3], g, r[:, 3:5], s, r[:, 5:], np.zeros(6), gtsam.noiseModel.Unit.Create(6))
    return gtsam.LinearContainerFactor(jac, values)  # keeps a copy of just its keys' values


def gm_factor(k0: int, k1: int, phi: float, sigma: float) -> gtsam.LinearContainerFactor:
    """Gauss–Markov link g1 = φ·g0 + w between two correlated-error variables.

    It is linear, so it goes in as a linear factor (exact for vector variables): gtsam then
    evaluates it in C++ instead of calling back into Python at every relinearisation.
    """
    zero = gtsam.Values()
    zero.insert(k0, np.zeros(2))
    zero.insert(k1, np.zeros(2))
    jac = gtsam.JacobianFactor(k0, (-phi / sigma) * np.eye(2), k1, np.eye(2) / sigma, np.zeros(2),
                               gtsam.noiseModel.Unit.Create(2))
    return gtsam.LinearContainerFactor(jac, zero)
