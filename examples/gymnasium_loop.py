import gymnasium as gym
import numpy as np
import torch

from torchsga.func import per_env_grads
from torchsga.optim import EligibilityTraces
from torchsga.policies import CategoricalPolicy

torch.set_num_threads(1)
torch.manual_seed(1)
N = 32  # one policy acting in 32 CartPoles; the Sutton-Barto reward: 0 per step, -1 when the pole falls
envs = gym.make_vec("CartPole-v1", num_envs=N, sutton_barto_reward=True)
envs = gym.wrappers.vector.RecordEpisodeStatistics(envs)  # episode lengths in envs.length_queue (the last 100)
policy = CategoricalPolicy(4, 2, hidden_sizes=(32,))
traces = EligibilityTraces(policy.named_parameters(), num_envs=N, gamma=0.99, baseline=0.0)
opt = torch.optim.Adam(policy.parameters(), lr=0.01, betas=(0.9, 0.99), eps=3e-4)  # eps: see the guide

obs, _ = envs.reset(seed=1)
valid = np.ones(N, dtype=bool)  # NEXT_STEP autoreset: the step after an episode's end only resets
steps, mean_length = 0, 0.0
while mean_length < 475 and steps < 300_000:  # the mean length of the last 100 episodes
    obs = torch.as_tensor(obs)
    with torch.no_grad():
        action = policy(obs).sample()
    elig = per_env_grads(policy, obs, action)  # {name: [N, *p.shape]}: each env's d/dW ln pi(a_n | o_n)
    obs, reward, terminated, truncated, _ = envs.step(action.numpy())
    done = terminated | truncated
    traces.step(reward, elig, done=done, valid=valid)  # D_n = e_n + gamma D_n, cleared at episode ends
    opt.step()  # W += lr-scaled (1 - gamma) mean_n[(r_n - b) D_n], through Adam
    valid, steps = ~done, steps + N
    if len(envs.length_queue) == 100:
        mean_length = float(np.mean(envs.length_queue))
    if steps % 40_000 == 0:
        print(f"{steps:,} env steps: mean length of the last 100 episodes {mean_length:.1f}")

print(f"mean length {mean_length:.1f} at {steps:,} env steps ({envs.episode_count:,} episodes; solved at 475)")
