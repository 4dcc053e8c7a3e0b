"""kpn_core: KeypointNet (Suwajanakorn et al., NeurIPS 2018) in PyTorch.

The one entry point for using a trained model::

    from kpn_core import Detector
    detector = Detector.from_checkpoint("model.safetensors")
    prediction = detector(rgb_image, K=K)      # uv, z, points_cam, flag

Modules, one per concept (README.md has the map): geometry, dataset (the on-disk
format), dataset_writer, image_files, data (torch loading); shapes, renderer, photos,
cameras, instances, render_pool, render, photo_sources, backgrounds, augment (synthetic
data); config, model, losses, train, train_step, train_log, run_files, distributed,
finetune; metrics, eval, report; predict, crops, pose, fast, fused, export, hardware;
checkpoint, files, viz, logs; testing.
"""
__version__ = "0.1.0"
__all__ = ["Detector", "Prediction"]


def __getattr__(name: str):
    # Lazy, so `import kpn_core` (and the CLI's start-up) does not pay for torch.
    if name in __all__:
        from . import predict

        return getattr(predict, name)
    raise AttributeError(f"module 'kpn_core' has no attribute {name!r}")
