"""Child process that runs one pycolmap stage: ``python -m sfm_labels.worker PARAMS.json``.

COLMAP aborts the whole process on some failures (glog CHECKs) instead of raising,
so every native stage runs here, in a process of its own: a crash or a hang costs
the parent nothing but this process (see :func:`sfm_labels.reconstruct.run_stage`).
The parameters are a JSON object with a ``stage`` key; the exit status is 0 on
success, and anything COLMAP prints goes to the stage's log file. The worker leads a
session of its own (the terminal's Ctrl-C goes to the parent, which kills it) and
dies with its parent (``kpn_core.procs.die_with_parent``), so a parent killed by
SIGKILL leaves no COLMAP running.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def features(p: dict) -> None:
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = p["camera_model"]
    if p.get("camera_params"):
        reader.camera_params = p["camera_params"]
    if p.get("mask_dir"):  # COLMAP reads MASK_DIR/<image name>.png; no features where it is 0
        reader.mask_path = p["mask_dir"]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = p["threads"]
    extraction.max_image_size = p["max_image_size"]
    extraction.sift.max_num_features = p["max_num_features"]
    pycolmap.extract_features(
        p["database"],
        p["image_dir"],
        image_names=p["image_names"],
        camera_mode=pycolmap.CameraMode.SINGLE,  # one physical camera for the whole sequence
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def match(p: dict) -> None:
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = p["threads"]
    if p["method"] == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = p["overlap"]
        pairing.num_threads = p["threads"]
        pycolmap.match_sequential(
            p["database"], matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
        )
    else:
        pycolmap.match_exhaustive(p["database"], matching_options=matching, device=pycolmap.Device.cpu)


def mapping(p: dict) -> None:
    """Map, then write the largest model to ``out/best`` and a summary of all models."""
    import pycolmap

    out = Path(p["out"])
    out.mkdir(parents=True, exist_ok=True)
    if p["mapper"] == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.num_threads = p["threads"]
        opts.random_seed = p["seed"]
        opts.min_model_size = 2
        opts.mapper.num_threads = p["threads"]
        opts.mapper.random_seed = p["seed"]
        opts.mapper.bundle_adjustment.refine_focal_length = not p["fix_focal"]
        opts.mapper.global_positioning.use_gpu = False
        opts.mapper.bundle_adjustment.ceres.use_gpu = False
        models = pycolmap.global_mapping(p["database"], p["image_dir"], str(out), options=opts)
    else:
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = p["threads"]
        opts.random_seed = p["seed"]
        opts.min_model_size = 2  # small sequences are judged by the gates, not dropped silently
        opts.ba_refine_focal_length = not p["fix_focal"]
        opts.mapper.abs_pose_refine_focal_length = not p["fix_focal"]
        models = pycolmap.incremental_mapping(p["database"], p["image_dir"], str(out), options=opts)
    summary = [{"id": int(k), "registered": r.num_reg_images(), "points": r.num_points3D()} for k, r in models.items()]
    if models:
        best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        (out / "best").mkdir(exist_ok=True)
        best.write(str(out / "best"))
    (out / "models.json").write_text(json.dumps(summary))


STAGES = {"features": features, "match": match, "map": mapping}


PARENT_ENV = "SFM_LABELS_PARENT_PID"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if os.environ.get(PARENT_ENV):  # started by run_stage: never outlive it (it may be SIGKILLed)
        from kpn_core.procs import die_with_parent

        die_with_parent(int(os.environ[PARENT_ENV]))
    params = json.loads(Path(argv[0]).read_text())
    STAGES[params["stage"]](params)
    return 0


if __name__ == "__main__":
    sys.exit(main())
