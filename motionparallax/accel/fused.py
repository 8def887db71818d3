"""The training step without the TensorDict plumbing: the same modules, random draws and updates.

``train.fused=true`` (the default) runs each step of :func:`motionparallax.apps.train.run_training` as

    features → logits → a sampled action                    (the policy's own modules and sampler)
    env.step_arrays(action)                                 (what the env's ``_step`` does: move, code, learn)
    agent.loss.update(...)                                  (the NAC recurrences in closed form)
    env.reset_arrays(done) where a stimulus ended           (what ``_reset`` does), merged as TorchRL does

on plain tensors.  The TorchRL path (``env.step_and_maybe_reset``, the policy's ``ProbabilisticActor``, the
loss's ``forward`` and a backward pass) computes the same thing; ``tests/test_fused.py`` runs both from
one seed and compares every weight.  At B = 1 the plumbing costs more than the step's arithmetic
(README "Speed"), so the fused step is what makes a single eye fast; ``train.fused=false`` runs the
TorchRL path, e.g. for an env of your own that has only ``_step``/``_reset``.

Where the env offers ``native_step_args`` (the vergence env on the CPU, float32) and the agent is on the
CPU too, the first four lines are one call of the native operator ``vergence_step``
(:mod:`motionparallax.accel.operators`): the same draws and arithmetic as the modules, to float rounding
(``tests/test_native_step.py``), without a Python call per part.
"""

from __future__ import annotations

import torch

from motionparallax.accel import operators as native_step


def supports(env) -> bool:
    """Whether ``env`` offers the plain-tensor step (``step_arrays``/``reset_arrays``, as our envs do)."""
    return callable(getattr(env, "step_arrays", None)) and callable(getattr(env, "reset_arrays", None))


class FusedStep:
    """One training step on plain tensors; see the module docstring.

    Args:
        env: one of our active-coding envs (:func:`supports`).
        agent: the :class:`~motionparallax.runtime.factory.Agent` (scaler, Gibbs policy, critic, NAC loss).

    ``step(obs)`` takes the current observation (a mapping with ``"pooled_activity"``, ``(B, F)``) and
    returns ``(out, next_obs, diagnostics)``: ``out = {"action": (B,), "next": {...}}`` as the TorchRL
    step's output (next observation, ``"reward"`` ``(B, 1)``, done flags), ``next_obs`` the observation the
    policy acts on next (a new stimulus' first view where one ended), ``diagnostics`` the loss's.
    """

    def __init__(self, env, agent) -> None:
        if not supports(env):
            raise TypeError(f"{type(env).__name__} has no step_arrays/reset_arrays; use train.fused=false")
        self.env, self.agent = env, agent
        self._agent_cache: dict = {}

    def sample(self, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, F)`` pooled activity → ``(B,)`` action indices drawn from the Gibbs policy (eq. 2.10), by
        the same sampler and draws as the TorchRL policy (``torch.distributions.Categorical``), and the
        features they were drawn from."""
        if pooled.dim() == 2 and native_step.can_act(self.agent.scaler, self.agent.gibbs.weight):
            return native_step.policy_sample(self.agent.scaler, self.agent.gibbs.weight, pooled)
        features = self.agent.scaler(pooled)
        logits = self.agent.gibbs(features)
        return torch.distributions.Categorical(logits=logits, validate_args=False).sample(), features

    def _native_args(self, pooled: torch.Tensor) -> list | None:
        """The env's arguments of the one-call native step, where the env, the agent and ``pooled`` allow it."""
        args = getattr(self.env, "native_step_args", None)
        if args is None or pooled.dim() != 2 or not native_step.can_act(self.agent.scaler, self.agent.gibbs.weight):
            return None
        return args()

    @torch.no_grad()
    def step(self, obs, update_stats: bool = False) -> tuple[dict, dict, dict]:
        """One step from ``obs``; with ``update_stats`` the feature statistics also take the next state's pooled
        activity (``agent.scaler.update(next_obs["pooled_activity"])``, which the caller then leaves out)."""
        pooled = obs["pooled_activity"]
        env_args = self._native_args(pooled)
        if env_args is not None:  # policy, move, crop, code, learn and the NAC update in one native call
            scaler = self.agent.scaler
            update_stats_here = update_stats and scaler.tracks_stats
            (action, p, err, reward, disp, verg, ret, it, done_, term, trunc, td_error, avg_reward, entropy,
             ng_norm) = native_step.vergence_step(
                pooled.contiguous(), *native_step.agent_args(self.agent, self._agent_cache), *env_args, scaler.count,
                scaler.rate, update_stats_here)
            nxt = {"pooled_activity": p, "reconstruction_error": err, "disparity": disp, "vergence": verg,
                   "retinal_disparity": ret, "iteration": it, "reward": reward, "done": done_, "terminated": term,
                   "truncated": trunc}
            diag = {"td_error": td_error, "avg_reward": avg_reward, "entropy": entropy, "natural_gradient_norm": ng_norm}
        else:
            update_stats_here = False
            action, features = self.sample(pooled)
            nxt = self.env.step_arrays(action)
            diag = self.agent.loss.update(pooled, action, nxt["pooled_activity"], nxt["reward"], features)
        done = nxt["done"].reshape(-1)
        if bool(done) if done.numel() == 1 else bool(done.any()):
            fresh = self.env.reset_arrays(done)
            if bool(done.all()):
                new = fresh
            else:  # as TorchRL's maybe_reset: the reset eyes' new views, the others' next ones
                keep = done.view(-1, 1)
                new = {k: torch.where(keep, v, nxt[k]) for k, v in fresh.items()}
            update_stats_here = False  # the native step left them for the new stimuli's views
        else:
            new = {k: v for k, v in nxt.items() if k != "reward"}
        if update_stats and not update_stats_here:
            self.agent.scaler.update(new["pooled_activity"])
        return {"action": action, "next": nxt}, new, diag
