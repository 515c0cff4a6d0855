"""Rendering writes real images: a frame per step, with agents drawn where they are."""

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from envs.navigation import EnvParams, reset, step
from envs.render import draw_state, save_gif


def test_gif_has_one_frame_per_state(tmp_path):
    params = EnvParams(max_agents=4)
    _, state = reset(jax.random.PRNGKey(0), params, 3)

    def body(s, k):
        _, s, *_ = step(k, s, jnp.ones((4, 2)) * 0.3, params)
        return s, s

    _, states = jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), 6))
    path = save_gif(states, params, str(tmp_path / "traj.gif"))
    with Image.open(path) as im:
        assert im.n_frames == 6
        im.seek(3)
        arr = np.asarray(im.convert("RGB"))
        assert arr.std() > 5  # not a blank frame


def test_draw_state_places_agents():
    params = EnvParams(max_agents=5)
    _, state = reset(jax.random.PRNGKey(2), params, 2)
    ax = draw_state(state, params)
    circles = [p for p in ax.patches if p.get_gid() == "agent"]
    centres = sorted(tuple(np.round(c.center, 5)) for c in circles)
    assert len(circles) == 2 and sum(p.get_gid() == "obstacle" for p in ax.patches) == 3
    assert centres == sorted(tuple(np.round(p, 5)) for p in np.asarray(state.agent_pos[:2]))
