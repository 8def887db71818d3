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

:class:`FusedStep` calls only the modules' methods (which may be the accelerated ones); it calls no native
operator itself.  The native step, :class:`motionparallax.accel.step.NativeStep`, draws the action natively
and, for vergence, sideways parallax and looming on the CPU, runs the first four lines as one operator call;
:func:`motionparallax.accel.select_step` picks one of them for a config.
"""

from __future__ import annotations

import torch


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

    def sample(self, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, F)`` pooled activity → ``(B,)`` action indices drawn from the Gibbs policy (eq. 2.10), by
        the same sampler and draws as the TorchRL policy (``torch.distributions.Categorical``), and the
        features they were drawn from."""
        features = self.agent.scaler(pooled)
        logits = self.agent.gibbs(features)
        return torch.distributions.Categorical(logits=logits, validate_args=False).sample(), features

    def transition(self, pooled: torch.Tensor, update_stats: bool) -> tuple[torch.Tensor, dict, dict, bool]:
        """Act, step the env and update the agent from ``pooled``: ``(action, next, diagnostics, stats_done)``,
        ``stats_done`` telling whether the feature statistics took ``next``'s pooled activity already."""
        action, features = self.sample(pooled)
        nxt = self.env.step_arrays(action)
        diag = self.agent.loss.update(pooled, action, nxt["pooled_activity"], nxt["reward"], features)
        return action, nxt, diag, False

    @torch.no_grad()
    def step(self, obs, update_stats: bool = False) -> tuple[dict, dict, dict]:
        """One step from ``obs``; with ``update_stats`` the feature statistics also take the next state's pooled
        activity (``agent.scaler.update(next_obs["pooled_activity"])``, which the caller then leaves out)."""
        action, nxt, diag, stats_done = self.transition(obs["pooled_activity"], update_stats)
        done = nxt["done"].reshape(-1)
        if bool(done) if done.numel() == 1 else bool(done.any()):
            fresh = self.env.reset_arrays(done)
            if bool(done.all()):
                new = fresh
            else:  # as TorchRL's maybe_reset: the reset eyes' new views, the others' next ones
                keep = done.view(-1, 1)
                new = {k: torch.where(keep, v, nxt[k]) for k, v in fresh.items()}
            stats_done = False  # the statistics take the new stimuli's views instead
        else:
            new = {k: v for k, v in nxt.items() if k != "reward"}
        if update_stats and not stats_done:
            self.agent.scaler.update(new["pooled_activity"])
        return {"action": action, "next": nxt}, new, diag
