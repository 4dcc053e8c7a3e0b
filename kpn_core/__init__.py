"""kpn_core: KeypointNet (Suwajanakorn et al., NeurIPS 2018) in PyTorch.

Modules, one per concept: geometry, dataset (the on-disk format), data (torch
loading), render, model, losses, train, eval, predict, checkpoint, config.
"""
__version__ = "0.1.0"
