"""EKF baselines in 3-D: the cofactor objective (before 52ac2ff) against the Cholesky one, median step time
and decisions, alternating in one process: python docs/bench_ekf_3d.py"""
import time, numpy as np, casadi as ca
import baselines.ekf_nmpc as ek
from nmpc_compare import MixtureFunction, Reward, System, make_controller
new = ek._quadratic_and_logdet
def old(diff, S):
    d = S.shape[0]
    if d <= 2:
        return new(diff, S)
    return ca.mtimes([diff.T, ca.inv_minor(S), diff]), ca.log(ca.det(S))
d = 3
A = ca.DM(np.eye(d) + 0.1 * np.eye(d, k=1))
B = ca.DM(np.r_[0, 0, 0.5])
sysm = System(dynamics=lambda x, u: ca.mtimes(A, x) + B * u + 0.05 * ca.sin(x), state_dim=d, inputs=[-1.0, 0.0, 1.0],
              process_noise=0.1 * np.eye(d), measurement_noise=0.2 * np.eye(d))
g = MixtureFunction(gm_weights=[1.0, -0.3], gm_means=[np.ones(d), np.zeros(d)], gm_covs=[np.eye(d), 0.5 * np.eye(d)],
                    dm_weights=[0.2], dm_points=[np.full(d, 0.5)])
rng = np.random.default_rng(0)
ys = rng.normal(0.3, 0.5, size=(40, d))
for name in ("ekf-ipopt", "ekf-bonmin"):
    ctrls, builds = {}, {}
    for tag, fn in (("old", old), ("new", new), ("old2", old), ("new2", new)):
        ek._quadratic_and_logdet = fn
        t = time.perf_counter(); c = make_controller(name, sysm, Reward(g), horizon=3, estimator="measurement"); builds[tag] = time.perf_counter() - t
        ctrls[tag] = c
    ek._quadratic_and_logdet = new
    times = {t: [] for t in ctrls}; picks = {t: [] for t in ctrls}
    for t in ctrls: ctrls[t].reset(np.random.default_rng(0))
    for k, y in enumerate(ys):
        for t, c in ctrls.items():
            dec = c.step(k, y); times[t].append(dec.wall_time_s); picks[t].append(dec.input_index)
    med = {t: np.median(v) * 1e3 for t, v in times.items()}
    print(f"{name}: median step ms old {med['old']:.2f}/{med['old2']:.2f}  new {med['new']:.2f}/{med['new2']:.2f}; "
          f"build s old {builds['old']:.2f}/{builds['old2']:.2f} new {builds['new']:.2f}/{builds['new2']:.2f}; "
          f"same decisions {picks['old'] == picks['new']} ({sum(a != b for a, b in zip(picks['old'], picks['new']))} differ)")
