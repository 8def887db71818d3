import pytest
import torch
from torchrl.envs.utils import check_env_specs


def make_env(build_parts, small_images, batch=1, **over):
    return build_parts([f"{k}={v}" for k, v in over.items()], batch=batch, images=small_images).env


@pytest.mark.parametrize("batch,phase", [(1, False), (3, False), (3, True)])
def test_check_env_specs(build_parts, small_images, batch, phase):
    env = make_env(build_parts, small_images, batch, **{"task.subpixel_phase": str(phase).lower()})
    assert env.subpixel_phase == phase
    check_env_specs(env)
    td = env.reset()
    scales = len(env.coder.coders)  # the default task's coarse, fine and finest
    assert scales == 3 and td["pooled_activity"].shape == (batch, scales * 288)
    assert td["reconstruction_error"].shape == (batch, scales)


@pytest.mark.parametrize(
    "task,moves,whole", [("vergence_thesis", (2.0, -2.0), True), ("vergence", (0.25, -0.5), False)]
)
def test_retinal_disparity_is_input_minus_vergence_and_stimuli_last_ten_steps(
    build_parts, small_images, task, moves, whole
):
    """The thesis' whole-pixel task and the default sub-pixel one: the vergence sums the moves, the retinal
    disparity is input minus vergence, a stimulus lasts ten steps, its disparity whole-pixel or continuous."""
    env = build_parts([f"task={task}"], batch=2, images=small_images).env
    actions = torch.tensor([env.actions.tolist().index(m) for m in moves])
    td = env.reset()
    d0 = td["disparity"].clone()
    for i in range(1, 11):
        td["action"] = actions
        out = env.step(td)
        nxt = out["next"]
        torch.testing.assert_close(nxt["vergence"][:, 0], (torch.tensor(moves) * i).clamp(-16, 16))
        torch.testing.assert_close(nxt["retinal_disparity"], nxt["disparity"] - nxt["vergence"])
        torch.testing.assert_close(nxt["disparity"], d0)
        assert nxt["truncated"].all() == (i == 10)
        assert (nxt["reward"] == -nxt["reconstruction_error"].sum(-1, keepdim=True)).all()
        td = nxt
    assert ((d0 >= -10) & (d0 <= 10)).all() and bool((d0 == d0.round()).all()) == whole


def test_zero_retinal_disparity_codes_better(build_parts, small_images):
    # Once the coder has learned from fixated views, identical views are coded better than disparate
    # ones: the reward carries the fixation signal.
    env = make_env(build_parts, small_images, batch=8)
    env.override_disparity = torch.zeros(8)
    for _ in range(30):
        env.reset()
        td = env.reset()
        td["action"] = torch.full((8,), 2)
        env.step(td)  # learns from the fixated views
    env.learn_coder = False
    e0 = env.reset()["reconstruction_error"].sum(-1).mean()
    env.override_disparity = torch.full((8,), 6.0)
    e6 = env.reset()["reconstruction_error"].sum(-1).mean()
    assert e0 < e6


def test_seeded_envs_repeat(build_parts, small_images):
    a = make_env(build_parts, small_images, batch=4)
    b = make_env(build_parts, small_images, batch=4)
    torch.testing.assert_close(a.reset()["disparity"], b.reset()["disparity"])
    a.set_seed(5)
    b.set_seed(5)
    torch.manual_seed(0)  # random actions come from the global RNG
    ra = a.rollout(12)
    torch.manual_seed(0)
    rb = b.rollout(12)
    torch.testing.assert_close(ra["next", "reward"], rb["next", "reward"])


def test_a_move_in_px_steps_the_eyes_as_the_action_that_makes_it(build_parts, small_images):
    """``step_moves`` (the evaluation's eye, agent.readout=mean) with the action set's moves is ``env.step`` of the
    actions, bit for bit; with a move between the set's, the vergence sums the moves."""
    a = make_env(build_parts, small_images, batch=3)
    b = make_env(build_parts, small_images, batch=3)
    a.learn_coder = b.learn_coder = False
    ta = a.reset()
    b.reset()
    idx = torch.tensor([0, 4, 7])
    for _ in range(3):
        ta["action"] = idx
        na = a.step(ta)["next"]
        nb = b.step_moves(b.actions[idx])
        for k in ("pooled_activity", "reconstruction_error", "vergence", "retinal_disparity", "reward"):
            assert torch.equal(na[k], nb[k]), k
        ta = na
    moved = b.step_moves(torch.tensor([0.1, -0.3, 0.05]))
    torch.testing.assert_close(moved["vergence"][:, 0], nb["vergence"][:, 0] + torch.tensor([0.1, -0.3, 0.05]))


def test_the_subpixel_phase_moves_both_windows_of_a_stimulus_alike(build_parts, small_images):
    """``task.subpixel_phase``: each stimulus draws one phase in [0, 1) from the env's generator, and both windows
    lie that far right of where they would (the left one off whole pixels too) for its ten steps; the next
    stimulus draws another.  It is part of the env's state (resume).  Off, the phase stays 0 and the stimuli are
    the ones drawn before the option existed (no extra draws)."""
    on = build_parts(["task.subpixel_phase=true", "coder.backend=torch"], batch=3, images=small_images).env
    off = build_parts(["coder.backend=torch"], batch=3, images=small_images).env
    td = on.reset()
    ref = off.reset()
    phase = on._phase.clone()
    assert ((phase > 0) & (phase < 1)).all() and "_phase" in on.get_state() and "_phase" not in off.get_state()
    assert torch.equal(on._index, off._index) and torch.equal(on._disparity, off._disparity)  # drawn first
    assert torch.equal(off._phase, torch.zeros(3))
    torch.testing.assert_close(on.left_x(), on._x0.float() + phase)
    want = on.bank.crop(
        torch.cat([on._index, on._index]),
        torch.cat([on._x0, on._x0]),
        torch.cat([on._y0, on._y0]),
        torch.cat([phase, phase + td["retinal_disparity"].view(-1)]),
    )
    torch.testing.assert_close(on._views, want)
    assert not torch.equal(ref["reconstruction_error"], td["reconstruction_error"])
    for _ in range(9):
        td["action"] = torch.full((3,), 2)
        td = on.step(td)["next"]
        assert torch.equal(on._phase, phase)  # one phase for the stimulus' ten steps
    td["action"] = torch.full((3,), 2)
    assert on.step(td)["next", "truncated"].all()
    on.reset()
    assert not torch.equal(on._phase, phase)  # a new stimulus, a new phase
    state = on.get_state()
    again = build_parts(["task.subpixel_phase=true", "coder.backend=torch"], batch=3, images=small_images).env
    again.set_state(state)
    assert torch.equal(again._phase, on._phase)


def test_the_phase_keeps_the_farthest_right_window_inside_the_bank(build_parts, small_images):
    """With the phase the right window can lie a pixel further right (a phase of 1 − 2⁻²⁴ rounds φ + d − v up to a
    whole pixel), so the bank keeps a pixel more margin: the window farthest right still fits."""
    import numpy as np

    env = build_parts(["task.subpixel_phase=true"], batch=2, images=small_images).env
    env.reset()
    lo = int(np.ceil(env.bank.margin)) + 1
    reach = env.max_disparity + env.max_vergence
    for phase in (0.5, 1 - 2**-24):
        for sign in (1, -1):
            x_hi = int(env.bank.widths[env._index].min()) - env.bank.view - lo
            env._x0[:] = x_hi if sign > 0 else lo
            env._disparity[:], env._vergence[:] = sign * env.max_disparity, -sign * env.max_vergence
            env._phase[:] = phase
            assert torch.isfinite(env.observe_arrays(False)["reconstruction_error"]).all()
    assert env.bank.margin == reach + 1
