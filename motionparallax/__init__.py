"""motionparallax: autonomous learning of active depth perception.

Sparse coding (matching pursuit over a learnable dictionary) and a natural actor-critic learn together
from one cost, the coder's reconstruction error, to move the eye so that the object stays fixated.

Importing the package loads nothing heavy and changes no process-wide setting: each public name is
imported from its module on first use (PEP 562), so ``import motionparallax.apps.train`` does not load
torch before the training app's launcher (:mod:`motionparallax.apps.launch`) has set what it needs.
"""

from importlib import import_module as _import_module

_EXPORTS = {  # public name → the module that defines it
    "DepthEstimator": "motionparallax.depth.estimator",
    "DepthResult": "motionparallax.depth.estimator",
    "DepthHead": "motionparallax.depth.head",
    "InverseDepthHead": "motionparallax.depth.head",
    "ParallaxEnv": "motionparallax.envs.parallax",
    "VergenceEnv": "motionparallax.envs.vergence",
    "MultiScaleCoder": "motionparallax.coding.coder",
    "SparseCode": "motionparallax.coding.coder",
    "SparseCoder": "motionparallax.coding.coder",
    "matching_pursuit": "motionparallax.coding.coder",
    "pooled_activity": "motionparallax.coding.coder",
    "reconstruction_error": "motionparallax.coding.coder",
    "FeatureScaler": "motionparallax.agent.features",
    "VergenceAgent": "motionparallax.depth.disparity",
    "VergenceResult": "motionparallax.depth.disparity",
    "NaturalActorCriticLoss": "motionparallax.agent.nac",
    "Retina": "motionparallax.coding.retina",
    "ScaleSpec": "motionparallax.coding.retina",
}
__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'motionparallax' has no attribute {name!r}")
    value = getattr(_import_module(module), name)
    globals()[name] = value  # once imported, a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
