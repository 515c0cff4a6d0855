"""Drawing navigation's states and writing its trajectories as animated GIFs (matplotlib,
headless); ``envs.navigation.EnvState`` and ``EnvParams`` are the types drawn (read by field)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: no display is ever needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

_AGENT_COLOURS = plt.get_cmap("tab10")


def _unstack(states) -> list:
    t = np.asarray(states.agent_pos).shape[0]
    leaves = {k: np.asarray(getattr(states, k)) for k in states.__dataclass_fields__}
    return [type(states)(**{k: v[i] for k, v in leaves.items()}) for i in range(t)]


def draw_state(state, params, ax=None, show_edges: bool = True, title: str | None = None):
    """Draw agents (filled), goals (rings), obstacles (grey) and communication edges of one state."""
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    ax.clear()
    n = int(np.asarray(state.num_agents))
    a, g, o = (np.asarray(x) for x in (state.agent_pos, state.goal_pos, state.obstacle_pos))
    a, g = a[:n], g[:n]
    if show_edges:
        pos = np.concatenate([a, g, o])
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        i, j = np.nonzero(np.triu((d > 0) & (d < params.comm_radius), 1))
        # agent-to-anything edges only: these are the links an agent communicates over
        keep = i < n
        ax.add_collection(LineCollection(np.stack([pos[i[keep]], pos[j[keep]]], 1), colors="0.8", lw=0.5, zorder=0))
    for k in range(n):
        c = _AGENT_COLOURS(k % 10)
        ax.add_patch(plt.Circle(g[k], params.goal_radius, fill=False, ec=c, lw=1.5, zorder=1, gid="goal"))
        ax.add_patch(plt.Circle(a[k], params.agent_radius, color=c, zorder=3, gid="agent"))
    for p in o:
        ax.add_patch(plt.Circle(p, params.obstacle_radius, color="0.3", zorder=2, gid="obstacle"))
    w = params.world_size
    ax.set_xlim(-w, w)
    ax.set_ylim(-w, w)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title if title is not None else f"t = {int(np.asarray(state.t))}, N = {n}")
    return ax


def save_gif(states, params, path: str, fps: int = 8, trail: bool = True, title: str = "") -> str:
    """Write a trajectory (an ``EnvState`` whose leaves have a leading time axis) as a GIF."""
    frames = _unstack(states)
    fig, ax = plt.subplots(figsize=(5, 5))
    history = np.stack([np.asarray(f.agent_pos) for f in frames])

    def update(i):
        draw_state(frames[i], params, ax, title=f"{title} t = {int(np.asarray(frames[i].t))}".strip())
        if trail and i:
            n = int(np.asarray(frames[i].num_agents))
            for k in range(n):
                ax.plot(history[: i + 1, k, 0], history[: i + 1, k, 1], color=_AGENT_COLOURS(k % 10), lw=0.8, alpha=0.6)
        return ax.patches

    anim = animation.FuncAnimation(fig, update, frames=len(frames), blit=False)
    anim.save(path, writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return path
