"""The picture any network system has: the norm of each agent's error state over an episode
(``NetworkSystem.error_state``), drawn as it goes (matplotlib, headless)."""

from __future__ import annotations

import numpy as np


def plot_errors(errors: np.ndarray, num_agents: int, path: str, dt: float = 1.0, title: str = "", fps: int = 8) -> str:
    """``errors (T + 1, A, n)``, t = 0 first: ``||e_i(t)||`` of the first ``num_agents`` agents on a
    log scale, animated into ``path`` where it ends in ``.gif``, else saved as a figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    norms = np.linalg.norm(np.asarray(errors, np.float64)[:, :num_agents], axis=-1)  # (T + 1, N)
    t = np.arange(norms.shape[0]) * dt
    finite = norms[np.isfinite(norms) & (norms > 0)]
    lo, hi = (finite.min() / 2, finite.max() * 2) if finite.size else (1e-3, 1.0)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    cmap = plt.get_cmap("tab10")

    def draw(k):
        ax.clear()
        for i in range(norms.shape[1]):
            ax.plot(t[: k + 1], np.maximum(norms[: k + 1, i], lo), color=cmap(i % 10), lw=1.0)
        ax.set_yscale("log")
        ax.set_xlim(t[0], max(t[-1], t[0] + 1e-6))
        ax.set_ylim(lo, hi)
        ax.set_xlabel("step" if dt == 1.0 else "time")
        ax.set_ylabel("|error state| per agent")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        return ax.lines

    if str(path).endswith(".gif"):
        anim = animation.FuncAnimation(fig, draw, frames=len(t), blit=False)
        anim.save(str(path), writer=animation.PillowWriter(fps=fps))
    else:
        draw(len(t) - 1)
        fig.tight_layout()
        fig.savefig(str(path), dpi=120)
    plt.close(fig)
    return str(path)
