"""The belief confound: every planner with the memoryless N(y_k, R) and with the EKF."""
from experiments.robot_wall import make_study as _base

def make_study():
    c = [("deterministic", {}),
         ("deterministic", {"estimator": "ekf"}, "det-ekf"),
         ("stochastic-tree", {}),
         ("stochastic-tree", {"estimator": "ekf"}, "tree-ekf"),
         ("particle", {}),
         ("particle", {"estimator": "ekf"}, "particle-ekf"),
         ("ekf-ipopt", {"estimator": "measurement"}, "ekf-ipopt-meas"),
         ("ekf-ipopt", {})]
    return _base().replace(experiment="audit-estimator", controllers=c)   # 100 runs x 40 steps, seed 2024
