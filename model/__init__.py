"""torch ``nn.Module``s of EgoFlow, importable as ``egoflow_warp.model``."""

from .film import FiLM, FiLMMambaLayer
from .mamba import SCAN_IMPLS, BiMamba, Mamba, MambaConfig, available_scan_impls

__all__ = ["FiLM", "FiLMMambaLayer", "Mamba", "BiMamba", "MambaConfig", "SCAN_IMPLS", "available_scan_impls"]
