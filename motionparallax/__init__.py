"""motionparallax: autonomous learning of active depth perception.

Sparse coding (matching pursuit over a learnable dictionary) and a natural actor-critic learn together
from one cost, the coder's reconstruction error, to move the eye so that the object stays fixated.
"""

from .depth import DepthEstimator, DepthResult
from .depth_head import DepthHead
from .envs.parallax import ParallaxEnv
from .coder import MultiScaleCoder, SparseCode, SparseCoder, matching_pursuit, pooled_activity, reconstruction_error
from .envs.vergence import VergenceEnv
from .features import FeatureScaler
from .inference import VergenceAgent, VergenceResult
from .nac import NaturalActorCriticLoss
from .retina import Retina, ScaleSpec

__all__ = [
    "DepthEstimator", "DepthHead", "DepthResult", "FeatureScaler", "ParallaxEnv", "MultiScaleCoder", "NaturalActorCriticLoss", "Retina", "ScaleSpec", "SparseCode",
    "SparseCoder", "VergenceAgent", "VergenceEnv", "VergenceResult", "matching_pursuit", "pooled_activity",
    "reconstruction_error",
]
__version__ = "0.1.0"
