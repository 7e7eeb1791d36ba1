"""CartPole-v1 with the defaults ``python train.py --env CartPole-v1`` uses, 5 seeds.

Prints, per seed, the environment step at which the mean standard return of the last 100 episodes
first reaches 475 and its final value after 300,000 steps, and draws the 5 learning curves
(docs/img/cartpole_seeds.png, shown in the README). The defaults (``PRESETS[("CartPole-v1", "shared")]`` in
torchsga/experiment/config.py): 32 environments sharing a 4-32-2 tanh MLP categorical policy,
per-environment traces with gamma = 0.99 and baseline 0, the SGA direction through Adam (lr 0.01,
betas (0.9, 0.99)), and Gymnasium's ``sutton_barto_reward=True`` (0 per step, -1 when the pole falls). CartPole's
standard return is +1 per step, so it equals the episode length, which is what is reported.

    python benchmarks/cartpole.py               # about 1-5 minutes on 2 cores
"""

from __future__ import annotations

from _gym_seeds import figure, parse_args, save, train

from torchsga.experiment.episodes import first_step_reaching, moving_mean


def main() -> None:
    a = parse_args(__doc__.splitlines()[0], [1, 2, 3, 4, 5], "cartpole_seeds.png")
    curves, hits = {}, {}
    print(f"{'seed':>4} {'env steps to 475':>17} {'final mean of 100':>18} {'episodes':>9} {'wall (s)':>9}")
    for seed in a.seeds:
        result, wall = train("CartPole-v1", seed, a.overrides)
        eps = result.runner.episodes.episodes
        hit = first_step_reaching(eps, 475.0, column="length")
        hits[seed] = hit
        curves[seed] = [t.numpy() for t in moving_mean(eps, "length")]
        print(f"{seed:>4} {hit if hit is not None else 'not reached':>17} {result.final_mean:>18.1f} {len(eps):>9,} {wall:>9.1f}")
    reached = sum(h is not None and h <= 300_000 for h in hits.values())
    print(f"\n{reached} of {len(a.seeds)} seeds reached a mean of 475 over 100 episodes within 300,000 env steps")
    if a.overrides:
        return
    fig, ax = figure()
    for i, (seed, (x, y)) in enumerate(curves.items()):
        hit = hits[seed]
        label = f"seed {seed}: 475 at {hit:,} steps" if hit is not None else f"seed {seed}: 475 not reached"
        line, = ax.plot(x, y, lw=1.4, alpha=0.9, ls=("-", "--", "-.", ":", "-")[i % 5], label=label)
        if hit is not None:
            ax.plot([hit], [475], marker="o", ms=5, color=line.get_color())
    ax.axhline(475, color="0.4", ls=":", lw=1)
    ax.set_xlim(0, max(300_000, max(float(x[-1]) for x, _ in curves.values() if len(x))))
    save(fig, ax, a.out, "CartPole-v1: SGA with per-env traces through Adam, train.py defaults\n"
                         "(curves that reach 500 overlap there)")


if __name__ == "__main__":
    main()
