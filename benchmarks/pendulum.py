"""Pendulum-v1 with a Gaussian policy and the defaults ``python train.py --env Pendulum-v1`` uses,
against a uniform random policy.

Prints, per seed, the mean return of the first and of the last 100 episodes (95% t-intervals) and
that of a uniform random policy (actions uniform in [-2, 2], 400 episodes) with the difference's 95%
Welch interval, and draws the learning
curves against the random policy's band (docs/img/pendulum_seeds.png, shown in docs/guides/gymnasium.md). The
defaults are ``PRESETS[("Pendulum-v1", "shared")]`` in torchsga/experiment/config.py.

    python benchmarks/pendulum.py               # a few minutes on 2 cores
"""

from __future__ import annotations

import torch
from _gym_seeds import figure, parse_args, save, train

from torchsga.experiment.episodes import moving_mean
from torchsga.stats import mean_ci, welch_ci


def random_policy_returns(episodes: int, seed: int) -> torch.Tensor:
    """Returns of ``episodes`` Pendulum-v1 episodes under actions uniform in the action box."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    env.action_space.seed(seed)
    out = []
    for i in range(episodes):
        env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            total += float(r)
            done = term or trunc
        out.append(total)
    env.close()
    return torch.tensor(out, dtype=torch.float64)


def main() -> None:
    a = parse_args(__doc__.splitlines()[0], [1, 2, 3], "pendulum_seeds.png",
                   **{"--random-episodes": dict(type=int, default=400)})
    rand = random_policy_returns(a.random_episodes, seed=10_000)
    rm, rh = mean_ci(rand)
    print(f"uniform random policy: mean return {rm:.1f} ± {rh:.1f} (95% CI, {len(rand)} episodes)\n")
    print(f"{'seed':>4} {'first 100 episodes':>20} {'last 100 episodes':>20} {'last - random':>16} {'wall (s)':>9}")
    curves = {}
    for seed in a.seeds:
        result, wall = train("Pendulum-v1", seed, a.overrides)
        eps = result.runner.episodes.episodes
        rets = eps.column("return")
        fm, fh = mean_ci(rets[:100])
        lm, lh = mean_ci(rets[-100:])
        diff, half = welch_ci(rets[-100:], rand)  # 95% Welch interval of the difference
        curves[seed] = [t.numpy() for t in moving_mean(eps, "return")]
        print(f"{seed:>4} {fm:>11.1f} ± {fh:>6.1f} {lm:>11.1f} ± {lh:>6.1f} {diff:>+9.1f} ± {half:>5.1f} {wall:>9.1f}")
    if a.overrides:
        return
    fig, ax = figure()
    for seed, (x, y) in curves.items():
        ax.plot(x, y, lw=1.4, label=f"seed {seed}")
    ax.axhspan(rm - rh, rm + rh, color="0.5", alpha=0.3, label="uniform random policy (95% CI)")
    ax.axhline(rm, color="0.3", lw=1)
    print()
    save(fig, ax, a.out, "Pendulum-v1: Gaussian MLP policy, plain SGA (no critic), train.py defaults")


if __name__ == "__main__":
    main()
