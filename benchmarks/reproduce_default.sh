#!/usr/bin/env bash
# Reproduce kpn_core/models/default.safetensors (docs/models.md), then print its figures next to
# the shipped one's: the data, eight training stages, calibration and an evaluation table.
#
#   make model                                   # = bash benchmarks/reproduce_default.sh runs/default
#   bash benchmarks/reproduce_default.sh RUNS    # about 6.3 hours on 2 CPU cores, from car32-black
#   STAGE1=kpn_core/models/car64-strided-points.safetensors bash benchmarks/reproduce_default.sh RUNS
#                                                # stage 1 as shipped: about 5.6 hours
#   SUPERVISED=1 bash benchmarks/reproduce_default.sh RUNS
#                                                # and the supervised baseline: about 3.2 hours more
#
# Stages: 1. the strided keypoint network with a joint O-Net, from car32-black (18,000 steps);
# 2. a classifier O-Net trained alone on 4,000 other procedural cars (20,000 steps); 3. the keypoint
# network of stage 1 trained on against that O-Net, frozen, with a 3D consistency term, half the
# pose noise and keypoints further apart (12,000 steps); 4. the O-Net that ships, trained alone on
# 8,000 other cars (50,000 steps); 5. stage 3 trained on at half the learning rate against stage 4's
# O-Net, frozen (12,000 steps); 6, 7, 8. each stage trained on the same way (12,000 steps each); then
# `kpn calibrate` fits the confidence to stage 8's keypoint network and stage 4's O-Net (recorded
# as its onet_from). The O-Net stages never run the keypoint network, so from car32-black they run
# beside stage 1, a thread each (docs/models.md); with STAGE1 given,
# every stage runs alone on THREADS threads. Every step whose output exists is skipped and a stage
# that was stopped resumes, so after a stop (Ctrl-C stops every stage, each after saving) run the
# same command again; a finished stage's `done` file holds its command (default.done the calibration's),
# and a run folder made by another recipe is refused rather than mixed in. Nothing outside RUNS is written.
# With SUPERVISED set, the supervised baseline trained alike follows: stages 3 and 5 to 8 again, in
# RUNS/supervised/, with --supervised (the 12 keypoints regressed to the renders' 12 landmarks, L2,
# instead of the unsupervised losses) and every other flag the same; its stage 8 joins the table.
set -euo pipefail
{  # read whole before any of it runs: bash reads a script as it goes, so an edit made during a run would shift it

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
case ${1:-} in
    -h | --help) sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    -*) echo "reproduce_default.sh: unknown option $1 (the one argument is the run folder; --help)" >&2; exit 2 ;;
esac
RUNS=${1:-runs/default}
KPN=${KPN:-$ROOT/.venv/bin/kpn}
PY=${PY:-$ROOT/.venv/bin/python}
THREADS=${THREADS:-2}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
[ -x "$KPN" ] || { echo "reproduce_default.sh: $KPN not found: run make setup first" >&2; exit 2; }
if [ -n "${STAGE1:-}" ]; then  # relative to where the command runs, as any path argument
    [ -f "$STAGE1" ] || { echo "reproduce_default.sh: STAGE1=$STAGE1: no such model file" >&2; exit 2; }
    STAGE1=$(realpath "$STAGE1")
fi
mkdir -p "$RUNS"
cd "$RUNS"

step() { echo "== $(date -u +%H:%M:%S) UTC: $*"; }

render() {  # OUT ARGS...: a render set, unless it exists
    local out=$1
    shift
    [ -d "$out" ] || { step "render $out"; "$KPN" render --category car --out "$out" --size 64 --workers 2 "$@"; }
}

stage() {  # OUT ARGS...: a training stage; resumed if it was stopped, skipped once done
    local out=$1
    shift
    if [ -f "$out/done" ]; then  # it holds the stage's command: a folder of another recipe is refused, not mixed in
        [ "$(cat "$out/done")" = "$*" ] || {
            echo "reproduce_default.sh: $RUNS/$out was made by another recipe than this script's: use a new run folder" >&2
            exit 2
        }
        return
    fi
    step "train $out"
    if [ -f "$out/config.json" ]; then  # stopped: the run has its configuration and data folders
        "$KPN" train --out "$out" --resume --threads "$THREADS"
    else
        "$KPN" train --out "$out" "$@" --threads "$THREADS"
    fi
    printf '%s\n' "$*" > "$out/done"
}

side_by_side() {  # wait for the background jobs PIDS...; a stop or a failure stops them all (each saves first)
    local stopping="" status=0 s
    stop_all() {
        [ -n "$stopping" ] && return  # a second SIGTERM would end a stage before it saves
        stopping=1
        for p in "$@"; do pkill -TERM -P "$p" 2>/dev/null || true; done
    }
    # shellcheck disable=SC2064  # the PIDs are fixed now
    trap "stop_all $*" INT TERM
    while [ -n "$(jobs -pr)" ]; do
        s=0
        wait -n || s=$?
        if [ "$s" -ne 0 ]; then
            [ "$status" -ne 0 ] || status=$s
            stop_all "$@"
        fi
    done
    trap - INT TERM
    return "$status"
}

NET=(--preset small --keypoints 12 --stride 2 --dilations 1,2,4,8,1,2,4,8 --augment-backgrounds pool/train
     --val cars_val --val-pairs 100 --workers 1)

STAGES=(5 6 7 8)  # stage 3 trained on at half the rate, each stage from the one before
LAST=stage${STAGES[-1]}  # what default.safetensors is calibrated from
# the model card in one line, stored in the file (kpn calibrate --note)
NOTE="shipped default (issues 9, 14): benchmarks/reproduce_default.sh (make model): the strided keypoint "
NOTE+="network of car64-strided-points.safetensors, trained 12,000 more steps against a classifier O-Net "
NOTE+="trained alone on 4,000 other procedural cars, frozen, with a 3D consistency term (weight 3), pose "
NOTE+="noise 0.05 and separation threshold 0.3, then four times 12,000 more at half the learning rate against "
NOTE+="another classifier O-Net, trained alone for 50,000 steps on 8,000 other cars (onet_from), which it "
NOTE+="ships with; procedural cars on random real photographs, 64 px (docs/models.md)"
CALIBRATE=(calibrate "$LAST" --onet onet_shipped --data cars_val --negatives pool/train --check-data cars_check
           --check-negatives pool/heldout --max-false-positive-rate 0.03 --note "$NOTE" --out default.safetensors)
if [ -f default.safetensors ] && [ "$(cat default.done 2>/dev/null)" != "${CALIBRATE[*]}" ]; then  # before hours of training
    echo "reproduce_default.sh: $RUNS/default.safetensors was made by another recipe than this script's: use a new run folder" >&2
    exit 2
fi

[ -d pool ] || { step "background pool"; "$KPN" backgrounds fetch --out pool; }
render cars_train --models 300 --pairs-per-model 20 --seed 1 --backgrounds none --roll-deg -20 20
render cars_val --models 30 --pairs-per-model 10 --seed 1001 --backgrounds pool/heldout
render cars_check --models 20 --pairs-per-model 5 --seed 2002 --backgrounds pool/heldout
render cars_onet --models 4000 --pairs-per-model 4 --seed 3 --backgrounds none --roll-deg -20 20
render cars_onet8k --models 8000 --pairs-per-model 4 --seed 3 --backgrounds none --roll-deg -20 20
step "evaluation sets"  # each set is skipped when it exists
"$PY" "$ROOT/benchmarks/eval_sets.py" --out eval14 --models 20 --pool pool

ONET=("${NET[@]}" --onet-kind classifier --onet-only --lr 1e-3 --lr-schedule cosine --lr-min-ratio 0.05
      --val-every 1000 --seed 3)
onets() {  # stage 2 (stage 3's O-Net) and stage 4 (the shipped one)
    stage onet --data cars_onet "${ONET[@]}" --steps 20000
    stage onet_shipped --data cars_onet8k "${ONET[@]}" --steps 50000
}
if [ -z "${STAGE1:-}" ]; then
    THREADS=1 stage stage1 --data cars_train "${NET[@]}" --init-checkpoint "$ROOT/kpn_core/models/car32-black.safetensors" \
        --loss-pose 1.0 --steps 18000 --lr-schedule cosine --lr-decay-start 14000 --lr-min-ratio 0.05 \
        --val-every 200 --seed 0 &
    stage1=$!
    THREADS=1 onets &
    side_by_side "$stage1" $!
    STAGE1=stage1/model.safetensors
else
    onets
fi
keypoint_stages() {  # PREFIX EXTRA...: stage 3 from stage 1, then stages 5 to 8 each from the one before, in PREFIX
    local pre=$1 start s
    shift
    stage "${pre}stage3" --data cars_train "${NET[@]}" --loss-pose 1.0 --onet-kind classifier --onet-mode pretrained \
        --onet-checkpoint onet/model.safetensors --init-checkpoint "$STAGE1" \
        --steps 12000 --lr 5e-4 --lr-schedule cosine --lr-decay-start 6000 --lr-min-ratio 0.05 \
        --loss-pose-noise 0.05 --loss-rigidity 3 --loss-separation-delta 0.3 --val-every 1000 --seed 2 "$@"
    start=${pre}stage3
    for s in "${STAGES[@]}"; do
        stage "${pre}stage$s" --data cars_train "${NET[@]}" --loss-pose 1.0 --onet-kind classifier --onet-mode pretrained \
            --onet-checkpoint onet_shipped/model.safetensors --init-checkpoint "$start/model.safetensors" \
            --steps 12000 --lr 2.5e-4 --lr-schedule cosine --lr-decay-start 3000 --lr-min-ratio 0.05 \
            --loss-pose-noise 0.05 --loss-rigidity 3 --loss-separation-delta 0.3 --val-every 1000 --seed "$s" "$@"
        start=${pre}stage$s
    done
}
keypoint_stages ""
[ -f default.safetensors ] || { step "calibrate"; "$KPN" "${CALIBRATE[@]}"; printf '%s\n' "${CALIBRATE[*]}" > default.done; }
BASELINE=()
if [ -n "${SUPERVISED:-}" ]; then  # the same stages, the keypoints regressed to the landmarks instead
    keypoint_stages supervised/ --supervised
    BASELINE=("supervised/$LAST/model.safetensors")
fi
step "evaluate: this run's model against the shipped one"
"$PY" "$ROOT/benchmarks/eval_table.py" --models default.safetensors "$ROOT/kpn_core/models/default.safetensors" \
    "${BASELINE[@]}" --sets eval14 --out eval
step "done: $RUNS/default.safetensors"
exit
}
