#!/usr/bin/env bash
# Training step time under OpenMP's two wait policies, side by side: PASSIVE (what kpn, the
# Makefile and the node set, because spinning threads lose most when other processes share the
# cores; docs/performance.md) against ACTIVE (threads spin between parallel regions).
#
#   bash benchmarks/wait_policy.sh RUN DATA [PAIRS] [STEPS]
#
# RUN: a training run folder (its config.json is trained again, from its own start files, in
# throw-away folders under /tmp; paths in it are resolved from RUN's parent, as the run's own
# command did); DATA: its training set; PAIRS interleaved PASSIVE/ACTIVE pairs, the order
# alternating (default 3); STEPS per run (default 250; the first 50 are warm-up). Run it with
# nothing else on the cores. Prints one JSON line per run and the ratio of the medians.
set -euo pipefail
[ $# -ge 2 ] || { sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
RUN=$(realpath "$1") DATA=$(realpath "$2") PAIRS=${3:-3} STEPS=${4:-250}
[ -f "$RUN/config.json" ] || { echo "wait_policy.sh: $RUN/config.json: no such file" >&2; exit 2; }
KPN=${KPN:-$ROOT/.venv/bin/kpn}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
cd "$(dirname "$RUN")"
one() {  # POLICY: one run, its seconds a step over steps 50..STEPS as a JSON line
    local out="$TMP/$1-$RANDOM"
    OMP_WAIT_POLICY=$1 "$KPN" train --config "$RUN/config.json" --data "$DATA" --out "$out" --steps "$STEPS" \
        --val-every 1000000 --log-every 25 --checkpoint-every 1000000 --no-progress --threads 2 > "$out.log" 2>&1 \
        || { echo "wait_policy.sh: kpn train failed, see:" >&2; tail -5 "$out.log" >&2; exit 1; }
    python3 - "$out/log.csv" "$1" <<'PY'
import csv, json, sys
rows = list(csv.DictReader(open(sys.argv[1])))
a = next(r for r in rows if int(r["step"]) == 50)
b = rows[-1]
s = (float(b["elapsed_s"]) - float(a["elapsed_s"])) / (int(b["step"]) - 50)
print(json.dumps({"policy": sys.argv[2], "steps": int(b["step"]) - 50, "s_per_step": round(s, 4)}))
PY
}
for ((i = 0; i < PAIRS; i++)); do
    if ((i % 2 == 0)); then one PASSIVE; one ACTIVE; else one ACTIVE; one PASSIVE; fi
done | tee "$TMP/runs.jsonl"
python3 - "$TMP/runs.jsonl" <<'PY'
import json, statistics, sys
runs = [json.loads(line) for line in open(sys.argv[1])]
med = {p: statistics.median(r["s_per_step"] for r in runs if r["policy"] == p) for p in ("PASSIVE", "ACTIVE")}
print(json.dumps({"median_s_per_step": med, "passive_over_active": round(med["PASSIVE"] / med["ACTIVE"], 3)}))
PY
