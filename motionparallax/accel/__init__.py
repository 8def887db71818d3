"""The only part that knows C/C++: the matching-pursuit kernel, the native step's operators, the build cache,
and the choice of the training step for a config (TorchRL, fused or native)."""
