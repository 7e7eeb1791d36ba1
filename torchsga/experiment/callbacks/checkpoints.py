"""Checkpoints by wall-clock time and by step count, at the end of a run and on an interrupt, each
with the run's policy file ``policy.pt`` beside it."""

from __future__ import annotations

import time
import warnings
from typing import Any

import torch
from torch import nn

from torchsga.experiment.callbacks.base import Callback
from torchsga.policies.artifacts import POLICY_FILE, policy_from_state, policy_settings, save_policy, select_agents

__all__ = ["Checkpoints", "run_policy", "policy_meta"]


class Checkpoints(Callback):
    """Asks the loop for a checkpoint every ``log.checkpoint_seconds`` of wall time (so that a kill
    loses at most that much work) and every ``log.checkpoint_interval`` steps (0: not by that
    rule); saves one when the run ends (also when a callback stopped it) and when a signal or a
    KeyboardInterrupt stopped it (not after a second signal, nor after an error: the last
    checkpoint written while the run was good is kept).

    Just after each checkpoint is written, the learner's policy
    (:meth:`~torchsga.learners.Learner.policy_module`, of the reported trials, taken just before
    the checkpoint) is written as ``policy.pt`` in the run folder (:func:`torchsga.policies.artifacts.save_policy`, with
    :func:`policy_meta`), so a run folder's ``policy.pt`` is the policy of its ``checkpoint.pt``'s
    step (if writing the checkpoint fails, no policy file is written; if writing the policy file
    fails, a warning says so and the previous ``policy.pt`` is kept). On torchrun every rank takes part and rank 0 writes the file: in shared mode rank 0's
    policy (the same on every rank); in trials mode every rank's block of trials, gathered to rank
    0 in the run's trial order. A learner without a policy module writes none (a warning says so)."""

    reads_runner = False

    def on_training_start(self, runner: Any) -> None:
        self._policy_ok = True
        self._pending: tuple[nn.Module, dict[str, Any]] | None = None
        # the policy is taken before the checkpoint (on torchrun a gather every rank joins, like the
        # checkpoint's own) and written only once the checkpoint is on disk, so that policy.pt is
        # never newer than checkpoint.pt
        self.loop.before_checkpoint(lambda: self._take_policy(runner))
        self.loop.after_checkpoint(lambda: self._write_policy(runner))

    def _take_policy(self, runner: Any) -> None:
        self._pending = None
        if not self._policy_ok or self.loop.run_dir is None:
            return
        try:
            policy = run_policy(runner)
        except (NotImplementedError, TypeError) as e:  # a user's learner or policy class: no policy file
            self._policy_ok = False
            warnings.warn(f"torchsga: no {POLICY_FILE} for this run ({e})", stacklevel=2)
            return
        if runner.primary and policy is not None:
            self._pending = (policy, policy_meta(self.loop.config, runner))

    def _write_policy(self, runner: Any) -> None:
        pending, self._pending = self._pending, None
        if pending is None or self.loop.run_dir is None:
            return
        policy, meta = pending
        try:
            save_policy(policy, self.loop.run_dir / POLICY_FILE, meta=meta)
        except (ValueError, OSError) as e:  # non-finite weights or a full disk: the checkpoint is written
            # and the last policy file stays (it is written atomically)
            warnings.warn(f"torchsga: {POLICY_FILE} not written at step {meta['step']:,} ({e})", stacklevel=2)

    def step_interval(self, runner: Any) -> int:
        every = self.loop.config.log.checkpoint_interval
        return runner.vector_steps(every) if every else 0

    def on_step(self, runner: Any) -> None:
        every, seconds = self.step_interval(runner), self.loop.config.log.checkpoint_seconds
        if (every and runner.step % every == 0) or (seconds and time.perf_counter() - self.loop.saved_at >= seconds):
            self.loop.request_checkpoint()  # on torchrun: saved on every rank if any rank asks

    def on_training_end(self, runner: Any, result: Any) -> None:
        loop = self.loop
        if result is not None:
            loop.save_checkpoint()
            if runner.primary:
                result.files["checkpoint"] = loop.checkpoint_path
                policy = loop.run_dir / POLICY_FILE if loop.run_dir is not None else None
                if policy is not None and policy.is_file():
                    result.files["policy"] = policy
        elif loop.interrupted and not loop.hard:
            loop.save_checkpoint()
            loop.saved = True


def _reported(runner: Any) -> nn.Module:
    """The policy of a one-process runner's reported trials (trials mode pads the batch with extra rows)."""
    policy = runner.learner.policy_module()
    K = getattr(policy, "n_agents", None)
    if runner.mode == "trials" and K is not None and K > runner.n:
        policy = select_agents(policy, range(runner.n))
    return policy


def run_policy(runner: Any) -> nn.Module | None:
    """The policy of a run's learner now: trials mode ``n_agents`` = the reported rows (trials, or
    sweep settings x trials, setting-major), shared mode the one policy. On torchrun (a runner with
    ``group`` and ``local``) every rank must call it; rank 0 gets every rank's trials gathered in
    the run's order, the other ranks None."""
    group = getattr(runner, "group", None)
    if group is None:
        return _reported(runner)
    local = _reported(runner.local)
    if runner.mode != "trials":
        return local if runner.primary else None
    import torch.distributed as dist

    part = (*policy_settings(local), {k: v.detach().cpu() for k, v in local.state_dict().items()})
    parts: list[Any] | None = [None] * group.world if runner.primary else None
    dist.gather_object(part, parts, dst=0)
    if not runner.primary:
        return None
    name, settings, _ = parts[0]
    sizes = [b - a for a, b in runner.blocks]  # each rank's trials
    settings_n = local.n_agents // sizes[group.rank]  # sweep settings (1 without a sweep)
    # rank r's row j is setting j // K_r, trial a_r + j % K_r; the run's row s * K + k (setting-major)
    state = {key: torch.cat([p[2][key].reshape(settings_n, k, *p[2][key].shape[1:]) for p, k in zip(parts, sizes)],
                            1).reshape(-1, *parts[0][2][key].shape[1:])
             for key in parts[0][2]}
    return policy_from_state(name, {**settings, "n_agents": settings_n * sum(sizes)}, state)


def policy_meta(config: Any, runner: Any) -> dict[str, Any]:
    """What a run's policy file says about the run (:func:`torchsga.policies.artifacts.policy_info`):
    learner, mode, env id, observation and action sizes, trials (None in shared mode), envs, the
    step, and the flat config, from which ``Config.from_flat(**config)`` rebuilds the run's env."""
    env, trials = runner.env, config.mode == "trials"
    return {"learner": config.run.learner, "mode": config.mode, "env_id": config.env.id,
            "obs_dim": int(env.obs_dim), "num_actions": getattr(env, "num_actions", None),
            "action_dim": getattr(env, "action_dim", None), "trials": config.run.trials if trials else None,
            "num_envs": None if trials else config.shared.num_envs, "sweep": bool(config.run.sweep),
            "step": int(runner.steps_done), "config": config.flat()}
