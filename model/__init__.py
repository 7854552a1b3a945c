"""torch ``nn.Module``s of EgoFlow, importable as ``egoflow_warp.model``."""
