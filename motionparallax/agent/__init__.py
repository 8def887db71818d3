"""The learner that moves the eye: feature scaling, the Gibbs policy and the natural actor-critic (thesis 2.3).

Pure torch.
"""
