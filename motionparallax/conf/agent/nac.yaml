# Natural actor-critic, Bhatnagar et al. 2009 algorithm 3 (thesis table 2.1).
actions: ${task.actions}   # the task's action set (px): vergence or eye-rotation changes
alpha: 0.1                  # critic and natural-gradient step
beta: 0.01                  # actor step
xi: 0.01                    # average-reward step
weight_decay: 0.01          # λ in θ ← θ(1 − βλ) + βw; 0 = the thesis' plain update
feature_transform: ${oc.select:task.feature_transform,none}  # none | sqrt of the pooled activity: the task's choice
                            # (vergence, looming sqrt), else none
feature_scaling: standardize # standardize (running mean/var) | standardize_l2 | rms_l2 | l2 | none
feature_rate: 0.001         # EMA rate of the running statistics
feature_stats: all          # all: every view the policy acts on; onset: only each stimulus' first view
feature_gain: 0.5           # standardised features are scaled by gain/sqrt(F), so ‖f‖ ≈ gain
feature_bias: 0.0           # a constant feature of this value (0 = none): per-action biases for the actor
anneal_steps: 10000         # τ: α, β, ξ scaled by 1/(1 + t/τ) — converge, then stay converged; null = constant (the thesis)
init_std: 0.01              # initial random weights of v and θ
readout: ${oc.select:task.readout,mode}  # how the eye acts when it does not explore (evaluation, inference):
                            # mode (the most probable action, the thesis) | mean (the policy's expected move,
                            # sub-pixel); the task's choice, else mode
