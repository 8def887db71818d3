"""The native training step: :class:`~motionparallax.accel.fused.FusedStep` with the policy's draw in one
operator call and, for the tasks whose views are a pair — vergence (two eyes), sideways parallax and looming
(two frames of a sweep) — on the CPU, the whole step in one call of ``pair_step``.

``pair_step`` (:mod:`motionparallax.accel.operators`, ``csrc/step.cpp``) does policy, move, crop, code, learn,
reward, NAC update and feature statistics with the same draws and arithmetic as the modules, to float
rounding (``tests/test_native_step.py``), without a Python call per part.  Its arguments are the agent's
:class:`~motionparallax.accel.operators.AgentArgs` (kept while the agent's tensors are the same) and the env's
:class:`~motionparallax.accel.operators.EnvArgs` (``step_args()`` of :class:`NativeVergenceEnv` and
:class:`NativeParallaxEnv`: what the pair is, read from the env's own state); where either cannot be had —
a GPU, a subclass with its own step — the fused step's transition runs instead.
"""

from __future__ import annotations

import torch

from motionparallax.accel import operators as ops
from motionparallax.accel.fused import FusedStep


class NativeStep(FusedStep):
    """The fused step with the native draw and, where the env offers :meth:`step_args`, the one-call step."""

    _agent_args: ops.AgentArgs | None = None

    def sample(self, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if pooled.dim() == 2 and ops.can_act(self.agent.scaler, self.agent.gibbs.weight):
            return ops.policy_sample(self.agent.scaler, self.agent.gibbs.weight, pooled)
        return super().sample(pooled)

    def env_args(self, pooled: torch.Tensor) -> ops.EnvArgs | None:
        """The env's arguments of the one-call step, where the env, the agent and ``pooled`` allow it."""
        step_args = getattr(self.env, "step_args", None)
        if step_args is None or pooled.dim() != 2 or not ops.can_act(self.agent.scaler, self.agent.gibbs.weight):
            return None
        return step_args()

    def agent_args(self) -> ops.AgentArgs:
        """The agent's arguments, looked up again only when θ or the statistics are other tensors than last time."""
        args = self._agent_args
        if args is None or not args.current(self.agent):
            args = self._agent_args = ops.AgentArgs.of(self.agent)
        return args

    def transition(self, pooled: torch.Tensor, update_stats: bool) -> tuple[torch.Tensor, dict, dict, bool]:
        env_args = self.env_args(pooled)
        if env_args is None:
            return super().transition(pooled, update_stats)
        stats_here = update_stats and self.agent.scaler.tracks_stats  # policy … NAC update in one native call
        (action, p, err, reward, _, _, shift, _, done, term, trunc, td_error, avg_reward, entropy, ng_norm) = (
            ops.pair_step(pooled, self.agent_args(), env_args, stats_here)
        )
        nxt = self.env.pair_observation(p, err, shift)  # the env's own observation of its moved state
        nxt.update({"reward": reward, "done": done, "terminated": term, "truncated": trunc})
        diag = {"td_error": td_error, "avg_reward": avg_reward, "entropy": entropy, "natural_gradient_norm": ng_norm}
        return action, nxt, diag, stats_here
