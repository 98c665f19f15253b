"""The robot-wall study with the tree search (and DP) also at placement="moment-matched"
(docs/hybrid_densities.md, "Narrow process noise"):

    nmpc-compare run docs/robot_wall_moment_matched.py --out out/robot-wall-mm
"""

from experiments.robot_wall import make_study
study = make_study().replace(experiment="robot-wall-mm", controllers=[
    "deterministic", "stochastic-tree", ("stochastic-tree", {"placement": "moment-matched"}, "tree-mm"),
    "stochastic-dp", ("stochastic-dp", {"placement": "moment-matched"}, "dp-mm")])
