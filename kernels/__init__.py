"""NVIDIA Warp kernels (CPU and CUDA, float32 and float64), importable as ``egoflow_warp.kernels``.

This sub-package depends only on warp and numpy (plus torch in :mod:`.torch_bridge`), never on
the rest of ``egoflow_warp``, so it can be lifted into another sampler as it is.
"""
