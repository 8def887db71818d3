"""motionparallax: autonomous learning of active depth perception.

Sparse coding (matching pursuit over a learnable dictionary) and a natural actor-critic learn together
from one cost, the coder's reconstruction error, to move the eye so that the object stays fixated.
"""

import os as _os
import sys as _sys

if "torch" not in _sys.modules:
    # torch's OpenMP workers spin ~300k iterations after every parallel region (GEMMs), taking the cores
    # that the native matching-pursuit kernel's threads need right after; a short spin keeps them free
    # (measured with 2 threads, B = 256: the kernel 22 → 13 ms a scale).  Read by libgomp when torch loads,
    # so it only takes effect if motionparallax is imported first; an explicit setting wins.
    _os.environ.setdefault("GOMP_SPINCOUNT", "10000")

from motionparallax.depth.estimator import DepthEstimator, DepthResult
from motionparallax.depth.head import DepthHead
from motionparallax.envs.parallax import ParallaxEnv
from motionparallax.coding.coder import MultiScaleCoder, SparseCode, SparseCoder, matching_pursuit, pooled_activity, reconstruction_error
from motionparallax.envs.vergence import VergenceEnv
from motionparallax.agent.features import FeatureScaler
from motionparallax.depth.disparity import VergenceAgent, VergenceResult
from motionparallax.agent.nac import NaturalActorCriticLoss
from motionparallax.coding.retina import Retina, ScaleSpec

__all__ = [
    "DepthEstimator", "DepthHead", "DepthResult", "FeatureScaler", "ParallaxEnv", "MultiScaleCoder", "NaturalActorCriticLoss", "Retina", "ScaleSpec", "SparseCode",
    "SparseCoder", "VergenceAgent", "VergenceEnv", "VergenceResult", "matching_pursuit", "pooled_activity",
    "reconstruction_error",
]
__version__ = "0.1.0"
