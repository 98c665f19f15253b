"""Regenerate the figures and the parameter table of docs/robot_wall_reward.md.

    python docs/make_figures.py

Writes docs/figures/robot_wall_reward.png and rewrites the table between the markers in
docs/robot_wall_reward.md from the parameters in nmpc_compare/examples/robot_wall.py, so the
page cannot drift from the code.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from nmpc_compare.examples import robot_wall  # noqa: E402
from nmpc_compare.plotting import plot_reward  # noqa: E402

DOCS = Path(__file__).resolve().parent
START, END = "<!-- table:start -->", "<!-- table:end -->"


def _tiny(v: float) -> str:
    """A coordinate that is zero up to the optimiser's tolerance, without its noise digits."""
    return "0 (|alpha| < 1e-8)" if abs(v) < 1e-8 else f"{v:.1e}"

def reward_facts(g) -> dict:
    """Maximum (found numerically) and a few characteristic values of the reward."""
    res = minimize(lambda z: -g(z)[0], x0=[1.0, 0.0], method="Nelder-Mead",
                   options=dict(xatol=1e-10, fatol=1e-14, maxiter=4000))
    xs, al = np.linspace(-1, 7, 801), np.linspace(-1, 1, 401)
    X, A = np.meshgrid(xs, al)
    Z = g(np.stack([X.ravel(), A.ravel()], axis=-1)).reshape(X.shape)
    i = np.unravel_index(np.argmin(Z), Z.shape)
    at = {x: float(g([x, 0.0])[0]) for x in (-0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)}
    return dict(argmax=res.x, max=-res.fun, argmin=(X[i], A[i]), min=Z[i], at=at)


def table() -> str:
    rows = ["| j | weight v_j | mean (x, alpha) | covariance D_j [[xx, x-alpha], [x-alpha, alpha-alpha]] | std (x, alpha) |",
            "|---|---:|---|---|---|"]
    for j, (w, m, c) in enumerate(zip(robot_wall.REWARD_WEIGHTS, robot_wall.REWARD_MEANS, robot_wall.REWARD_COVS), 1):
        rows.append(f"| {j} | {w:+.4f} | ({m[0]:g}, {m[1]:g}) | [[{c[0, 0]:g}, {c[0, 1]:g}], [{c[1, 0]:g}, {c[1, 1]:g}]] "
                    f"| ({np.sqrt(c[0, 0]):.3g}, {np.sqrt(c[1, 1]):.3g}) |")
    f = reward_facts(robot_wall.robot_wall_state_reward())
    rows.append("")
    rows.append(f"Measured by `docs/make_figures.py`: maximum {f['max']:.4f} at (x, alpha) = "
                f"({f['argmax'][0]:.4f}, {_tiny(f['argmax'][1])}) (Nelder-Mead from (1, 0)); minimum over the "
                f"plotted region {f['min']:.4f} at ({f['argmin'][0]:.2f}, {f['argmin'][1]:.2f}).")
    rows.append("")
    rows.append("| x (alpha = 0) | " + " | ".join(f"{x:g}" for x in f["at"]) + " |")
    rows.append("|---|" + "---:|" * len(f["at"]))
    rows.append("| g(x, 0) | " + " | ".join(f"{v:.3f}" for v in f["at"].values()) + " |")
    return "\n".join(rows)


def update_table(path: Path) -> None:
    text = path.read_text()
    a, b = text.index(START) + len(START), text.index(END)
    path.write_text(text[:a] + "\n" + table() + "\n" + text[b:])


def reward_figure(path: Path) -> None:
    g = robot_wall.robot_wall_state_reward()
    fig = plt.figure(figsize=(13.0, 4.8))
    ax1 = fig.add_subplot(1, 2, 1)
    plot_reward(g, ax=ax1, x_range=(-1, 7), alpha_range=(-1, 1),
                labels=("x (distance to the wall)", "alpha (orientation)"), value_label="g(x, alpha)", wall=0.0, title="reconstructed reward g(x, alpha): contours (wall at x = 0)")
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    plot_reward(g, ax=ax2, kind="surface", x_range=(-1, 7), alpha_range=(-1, 1),
                labels=("x (distance to the wall)", "alpha (orientation)"), value_label="g(x, alpha)", title="surface (Fig. 3 counterpart)")
    ax2.view_init(elev=30, azim=-125)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    (DOCS / "figures").mkdir(exist_ok=True)
    reward_figure(DOCS / "figures" / "robot_wall_reward.png")
    update_table(DOCS / "robot_wall_reward.md")
    print(table())


if __name__ == "__main__":
    main()
