"""rsl-rl `VecEnv` view of a `PushEnv`: the E x n robots are the batch rows, so rsl-rl's PPO is parameter-shared MAPPO.

Row r = e * n + i is robot i of world e. Observation groups: `policy` (E n, D) each robot's flat SAG vector;
`critic` (E n, T + n) the world's team state with robot i's one-hot appended (agent-indexed V(s, i)). Team
rewards are already per robot; dones and time-outs repeat per robot.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from rsl_rl.env import VecEnv

from .env import PushEnv


class RslPushEnv(VecEnv):
    def __init__(self, env: PushEnv):
        self.env = env
        self.num_envs = env.num_envs * env.num_robots
        self.num_actions = env.action_dim
        self.max_episode_length = env.max_episode_steps
        self.device = env.device
        self.cfg = {"task": env.spec.task_id, "num_worlds": env.num_envs, "num_robots": env.num_robots}
        self._agent_one_hot = torch.eye(env.num_robots, device=env.device).repeat(env.num_envs, 1)
        self._obs = env.reset()

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.episode_step.repeat_interleave(self.env.num_robots)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor):
        self.env.episode_step.copy_(value.view(self.env.num_envs, self.env.num_robots)[:, 0])

    def _to_tensordict(self, obs: dict) -> TensorDict:
        E, n = self.env.num_envs, self.env.num_robots
        policy = obs["policy"].reshape(E * n, -1)
        critic = torch.cat([obs["team"].repeat_interleave(n, dim=0), self._agent_one_hot], dim=-1)
        return TensorDict({"policy": policy, "critic": critic}, batch_size=[E * n], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._to_tensordict(self._obs)

    def step(self, actions: torch.Tensor):
        E, n = self.env.num_envs, self.env.num_robots
        obs, rew, terminated, truncated, info = self.env.step(actions.view(E, n, -1))
        self._obs = obs
        dones = (terminated | truncated).repeat_interleave(n)
        extras = {"time_outs": truncated.repeat_interleave(n), "log": info["log"]}
        return self._to_tensordict(obs), rew.reshape(-1), dones.long(), extras
