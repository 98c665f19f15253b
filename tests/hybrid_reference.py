"""Independent references for the tests: the hybrid prediction of METHOD.md section 3 and the
robot of section 6, written out in plain loops from the equations with numpy and scipy only
(nothing from nmpc_compare), so that a test compares the package against them."""

import itertools

import numpy as np
import scipy.linalg
from numpy.polynomial.hermite_e import hermegauss
from scipy.stats import multivariate_normal


def normal_pdf(x, mean, cov):
    """N(x; mean, cov), written out, for broadcast batches x, mean (..., d) and cov (..., d, d)."""
    e = np.asarray(x, float) - np.asarray(mean, float)
    c = np.broadcast_to(np.asarray(cov, float), e.shape + e.shape[-1:])
    sol = np.linalg.solve(c, e[..., None])[..., 0]
    return np.exp(-0.5 * np.sum(e * sol, axis=-1)) / np.sqrt(np.linalg.det(2 * np.pi * c))


def reference_moments(density):
    """Mean and covariance of a GM density (weights, means, covs): sum w m, sum w (C + (m - mean)(m - mean)^T)."""
    weights, means, covs = density
    mean = sum(w * np.asarray(m, float) for w, m in zip(weights, means))
    cov = sum(w * (np.asarray(C, float) + np.outer(np.asarray(m) - mean, np.asarray(m) - mean))
              for w, m, C in zip(weights, means, covs))
    return mean, cov


def reference_placement(density, rule="gauss-hermite", n=5, spread=2.5):
    """Dirac points mu_i and quadrature weights omega_i on the moments of a GM density (weights,
    means, covs): n nodes per axis (Gauss-Hermite, or a grid of +-spread) in standard-normal
    coordinates z, mapped by mu = m + V sqrt(Lambda) z onto the principal axes of C = V Lambda V^T;
    omega carries the Jacobian |det V sqrt(Lambda)| = sqrt(det C) of that map."""
    d = len(density[1][0])
    mean, cov = reference_moments(density)
    evals, evecs = scipy.linalg.eigh(cov)
    T = evecs * np.sqrt(evals)                                    # columns: the principal axes
    jacobian = abs(np.linalg.det(T))
    if rule == "gauss-hermite":
        nodes, W = hermegauss(n)                                  # for the weight exp(-z^2 / 2)
        W = W / W.sum()                                           # the weights of N(0, 1)
    else:
        nodes = np.linspace(-spread, spread, n)
        h = nodes[1] - nodes[0]
    points, omegas = [], []
    for idx in itertools.product(range(n), repeat=d):
        z = nodes[list(idx)]
        points.append(mean + T @ z)
        if rule == "gauss-hermite":
            # int f(x) dx = int f(m + T z) |det T| dz ~ sum_i W_i f(mu_i) |det T| / N(z_i; 0, I)
            std_normal = np.prod(np.exp(-0.5 * z ** 2) / np.sqrt(2.0 * np.pi))
            omegas.append(jacobian * np.prod(W[list(idx)]) / std_normal)
        else:                            # cell volume h^d in z, times the Jacobian
            omegas.append(jacobian * h ** d)
    return np.array(points), np.array(omegas)


def reference_predict(density, dynamics, Q, inputs, **placement):
    """f_{n+1} = sum_i alpha_i N(a(mu_i, u), Q) for every u, alpha_i = omega_i f_n(mu_i) normalised,
    and the lost mass 1 - sum_i omega_i f_n(mu_i). The rule "moment-matched" first replaces the
    density by the Gaussian of its mean and covariance, then places Gauss-Hermite nodes."""
    if placement.get("rule") == "moment-matched":
        density = ([1.0], *map(lambda a: [a], reference_moments(density)))
        placement = {**placement, "rule": "gauss-hermite"}
    points, omegas = reference_placement(density, **placement)
    f = np.zeros(len(points))
    for w, m, C in zip(*density):
        f += w * normal_pdf(points, m, C)
    alpha = omegas * f
    mass = alpha.sum()
    children = [(alpha / mass, [dynamics(p, u) for p in points], [Q] * len(points)) for u in inputs]
    return children, 1.0 - mass


def reference_expectation(density, terms):
    """E_f{g} = sum_l sum_j alpha_l v_j N(m_l; n_j, C_l + D_j) for a GM reward of terms (v_j, n_j, D_j)."""
    return sum(a * v * multivariate_normal(c, np.asarray(C) + np.asarray(D)).pdf(m)
               for a, m, C in zip(*density) for v, c, D in terms)


def reference_tree(belief, dynamics, Q, inputs, horizon, terms=None, **placement):
    """Every node of the tree over U^N from the GM belief (weights, means, covs), level by level.

    Returns the values E{g(x_0) + sum_n g(x_{n+1})} of every sequence, (|U|,)*N, for the GM reward
    ``terms`` (None: no values), and the lost mass of every expanded node."""
    level, values, lost = {(): belief}, {(): None if terms is None else reference_expectation(belief, terms)}, []
    for _ in range(horizon):
        nxt = {}
        for prefix, density in level.items():
            children, lost_mass = reference_predict(density, dynamics, Q, inputs, **placement)
            lost.append(lost_mass)
            for i, child in enumerate(children):
                nxt[prefix + (i,)] = child
                if terms is not None:
                    values[prefix + (i,)] = values[prefix] + reference_expectation(child, terms)
        level = nxt
    out = None
    if terms is not None:
        out = np.empty((len(inputs),) * horizon)
        for seq in level:
            out[seq] = values[seq]
    return out, np.array(lost)


#: The robot of METHOD.md section 6: a(x, u) = (x + vT sin(alpha), alpha + u), vT = 1, noise
#: std 0.5 and 0.05 for the process and the measurement, U = {-0.2, 0, 0.2}.
ROBOT_Q = ROBOT_R = np.diag([0.5 ** 2, 0.05 ** 2])
ROBOT_INPUTS = (-0.2, 0.0, 0.2)


def robot_dynamics(x, u):
    """a(x, u) for states x (..., 2) and a scalar input u (or its (1,) array)."""
    x, u = np.asarray(x, float), float(np.asarray(u, float).reshape(-1)[0])
    return np.stack([x[..., 0] + np.sin(x[..., 1]), x[..., 1] + u], axis=-1)


def robot_noise(x, u):
    """Q(x, u) = ROBOT_Q for states x (..., 2)."""
    return np.broadcast_to(ROBOT_Q, np.shape(x)[:-1] + (2, 2))


def reference_robot_lost_mass(y, horizon, **placement):
    """The largest |lost mass| over the robot's tree from the paper's belief N(y, R)."""
    _, lost = reference_tree(([1.0], [np.asarray(y, float)], [ROBOT_R]), robot_dynamics, ROBOT_Q, ROBOT_INPUTS,
                             horizon, **placement)
    return float(np.max(np.abs(lost)))
