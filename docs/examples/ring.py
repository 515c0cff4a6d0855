"""A ring of coupled damped oscillators: the network system of docs/bring_your_own_system.md."""

import jax
import jax.numpy as jnp
from flax import struct

from envs.system import GraphObs, NetworkSystem, SystemSpec, check_field


@struct.dataclass
class RingParams:
    max_agents: int = struct.field(pytree_node=False, default=6)
    episode_length: int = struct.field(pytree_node=False, default=40)
    stiffness: float = 1.0  # k
    damping: float = 0.05  # c: a lightly damped plant
    coupling: float = 0.5  # kappa
    base_damping: float = 1.0  # d of u_base = -d v
    dt: float = 0.1
    noise: float = 0.3  # w_t = noise * N(0, 1) * 0.9^t on the velocity

    def __post_init__(self):
        for name in ("stiffness", "coupling", "base_damping", "dt", "noise"):
            check_field(self, name, lambda v: v > 0, "must be > 0")


@struct.dataclass
class RingState:
    x: jax.Array  # (A, 2) [position, velocity]
    n: jax.Array  # () active agents
    t: jax.Array
    w: jax.Array  # (A, 2) the reconstructed disturbance


class Ring(NetworkSystem):
    name, params_class = "ring", RingParams

    def spec(self, p):
        return SystemSpec(
            action_dim=1,
            obs_dim=2,
            node_dim=2,
            edge_dim=1,
            disturbance_dim=2,
            num_node_types=1,
            max_agents=p.max_agents,
            num_nodes=p.max_agents,
            episode_length=p.episode_length,
        )

    def _mask(self, s):
        return jnp.arange(s.x.shape[0]) < s.n

    def _ring(self, s):
        i, m = jnp.arange(s.x.shape[0]), self._mask(s)
        nxt = (i[:, None] + 1) % s.n == i[None, :]
        return (nxt | nxt.T) & m[:, None] & m[None, :] & ~jnp.eye(len(i), dtype=bool)

    def nominal_model(self, s, u, p):
        x, v = s.x[:, 0], s.x[:, 1]
        pull = (self._ring(s) * (x[:, None] - x[None, :])).sum(1)
        v = v + p.dt * (-p.stiffness * x - p.damping * v - p.coupling * pull + u[:, 0])
        nxt = jnp.stack([x + p.dt * v, v], -1) * self._mask(s)[:, None]
        return s.replace(x=nxt, t=s.t + 1)

    def base_controller(self, s, p):
        return (-p.base_damping * s.x[:, 1:2]) * self._mask(s)[:, None]

    def error_state(self, s, p):
        return s.x

    def _observe(self, s, p):
        m, adj = self._mask(s), self._ring(s)
        return GraphObs(
            agent_obs=s.x,
            nodes=s.x,
            node_type=jnp.zeros(m.shape, jnp.int32),
            node_mask=m,
            adj=adj,
            edges=adj[..., None].astype(s.x.dtype),
            frame=jnp.zeros_like(s.x),
            agent_node=jnp.arange(m.shape[0]),
            agent_mask=m,
            disturbance=s.w,
            u_base=self.base_controller(s, p),
            t=s.t,
        )

    def reset(self, key, p, num_agents):
        n = self.check_num_agents(num_agents, p)
        x = jax.random.uniform(key, (p.max_agents, 2), minval=-1.0, maxval=1.0)
        x = x * (jnp.arange(p.max_agents) < n)[:, None]
        s = RingState(x=x, n=n, t=jnp.zeros((), jnp.int32), w=x)  # w_0 = x_0
        return self._observe(s, p), s

    def step(self, key, s, u, p):
        nxt = self.nominal_model(s, jnp.where(jnp.isfinite(u), u, 0.0), p)
        kick = p.noise * 0.9**nxt.t * jax.random.normal(key, (p.max_agents,)) * self._mask(s)
        w = jnp.stack([jnp.zeros_like(kick), kick], -1)
        s = nxt.replace(x=nxt.x + w, w=w)  # the plant is the model here, so w is the injected kick
        reward = -(s.x[:, 0] ** 2 + 0.1 * u[:, 0] ** 2) * self._mask(s)
        return self._observe(s, p), s, reward, s.t >= p.episode_length, {}
