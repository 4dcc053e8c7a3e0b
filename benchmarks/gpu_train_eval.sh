#!/usr/bin/env bash
# One-shot GPU measurement for issue 6 (run once, on a machine with one CUDA GPU).
#
#   1. training throughput of one step (eager fp32 vs channels_last + bf16 autocast),
#      paper net at 128 px and small net at 64 px, batch 32 and 128 pairs;
#   2. `kpn train` of the paper configuration on a car dataset for about TRAIN_S
#      seconds (steps sized from step 1's throughput), images/s from its log;
#   3. inference latency at batch 1 and 32 (eager fp32 vs the fast path), for the
#      trained model and with polyphase tiling on and off;
#   4. summary.json with the GPU name and the headline figures.
#
# Usage (from the repository root):
#   benchmarks/gpu_train_eval.sh CARS_DATASET [OUT_DIR] [TRAIN_S]
#
# CARS_DATASET is a kpn dataset directory. The GPU machine has no pyrender, so render
# it beforehand on a CPU machine and carry it over, e.g. (about 25 MB, one minute):
#   kpn render --category car --out shared/cars128 --models 10 --pairs-per-model 40 --size 128
# Needs torch with CUDA, numpy, opencv, safetensors, tqdm; scikit-image is optional.
set -euo pipefail

DATA=${1:?usage: benchmarks/gpu_train_eval.sh CARS_DATASET [OUT_DIR] [TRAIN_S]}
OUT=${2:-${OUT:-gpu_results}}
TRAIN_S=${3:-600}
PY=${PYTHON:-python3}
# Smoke test of this script on a CPU (minutes):
#   DEVICE=cpu CONFIGS=small:64 BATCHES=2 STEPS=1 TRAIN_BATCH=2 TRAIN_STEPS=2 REPEATS=2 benchmarks/gpu_train_eval.sh DATA OUT
CONFIGS=${CONFIGS:-paper:128 small:64}
TRAIN_STEPS=${TRAIN_STEPS:-}
DEVICE=${DEVICE:-cuda}
BATCHES=${BATCHES:-32 128}
STEPS_TIMED=${STEPS:-30}
TRAIN_BATCH=${TRAIN_BATCH:-32}
REPEATS=${REPEATS:-200}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT"
log() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$OUT/progress.log"; }

log "environment"
"$PY" - "$OUT/env.json" "$DEVICE" <<'EOF'
import json, sys, platform
import torch
if sys.argv[2] == "cpu":
    info = {"gpu": "none (CPU smoke test)", "torch": torch.__version__, "python": platform.python_version()}
else:
    assert torch.cuda.is_available(), "no CUDA GPU visible to torch"
    info = {"gpu": torch.cuda.get_device_name(0), "torch": torch.__version__, "cuda": torch.version.cuda,
            "cudnn": torch.backends.cudnn.version(), "bf16": torch.cuda.is_bf16_supported(), "python": platform.python_version()}
for mod in ("numpy", "cv2", "safetensors", "tqdm", "skimage"):
    try:
        __import__(mod); info[mod] = True
    except ImportError:
        info[mod] = False
json.dump(info, open(sys.argv[1], "w"), indent=1)
print(json.dumps(info))
EOF

log "1. training step throughput"
for B in $BATCHES; do
  "$PY" "$ROOT/benchmarks/train_throughput.py" --device "$DEVICE" --config $CONFIGS --batch "$B" --steps "$STEPS_TIMED" --warmup 2 \
    | tee -a "$OUT/train_throughput.jsonl"
done

log "2. kpn train, paper configuration, about ${TRAIN_S}s"
STEPS=$("$PY" - "$OUT/train_throughput.jsonl" "$TRAIN_S" "$TRAIN_BATCH" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
fast = max(r["fast_images_per_s"] for r in rows if r["config"] == rows[0]["config"])
# 2 x batch images per step; keep 20 % of the time for data loading and checkpoints.
print(max(10, int(0.8 * float(sys.argv[2]) * fast / (2 * int(sys.argv[3])))))
EOF
)
STEPS=${TRAIN_STEPS:-$STEPS}
log "   $STEPS steps of $TRAIN_BATCH pairs"
NW=$(( $(nproc) > 12 ? 12 : $(nproc) ))
START=$(date +%s)
"$PY" -m kpn_core.cli train --data "$DATA" --out "$OUT/run" --preset paper --device "$DEVICE" --batch-size "$TRAIN_BATCH" \
  --steps "$STEPS" --precision bf16 --channels-last --num-workers "$NW" --log-every 50 \
  --checkpoint-every 1000 --no-progress 2>&1 | tail -n 20 | tee "$OUT/train.log"
log "   wall $(( $(date +%s) - START ))s"

log "3. inference latency"
for TILE in 8 0; do
  "$PY" "$ROOT/benchmarks/inference.py" --device "$DEVICE" --model "$OUT/run/model.safetensors" --batch 1 32 \
    --repeats "$REPEATS" --warmup 3 --tile "$TILE" | tee -a "$OUT/inference.jsonl"
done

log "4. summary"
"$PY" - "$OUT" <<'EOF'
import csv, json, sys, statistics
from pathlib import Path
out = Path(sys.argv[1])
env = json.loads((out / "env.json").read_text())
thr = [json.loads(l) for l in (out / "train_throughput.jsonl").read_text().splitlines() if l.strip()]
inf = [json.loads(l) for l in (out / "inference.jsonl").read_text().splitlines() if l.strip()]
rows = list(csv.DictReader(open(out / "run" / "log.csv")))
ips = [float(r["images_per_s"]) for r in rows if r.get("images_per_s")]
summary = {
    "gpu": env["gpu"], "torch": env["torch"],
    "train_step_images_per_s": {f'{r["config"]}{r["image_size"]}_b{r["batch_pairs"]}': {"eager_fp32": r["eager_fp32_images_per_s"], "fast": r["fast_images_per_s"]} for r in thr},
    "kpn_train_images_per_s_median": statistics.median(ips[len(ips) // 2:]) if ips else None,
    "kpn_train_steps_logged": len(rows),
    "inference": {f'b{r["batch"]}_tile{r["tile"]}': {"eager_fp32_ms": r["eager_fp32_ms"], "fast_ms": r["fast_ms"], "speedup": r["speedup"],
                                                      "max_keypoint_diff_px": r["max_keypoint_diff_px"]} for r in inf},
}
(out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
print(json.dumps(summary, indent=1))
EOF
log "done: $OUT/summary.json"
