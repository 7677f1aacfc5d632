#!/usr/bin/env bash
# One prepared call on the GPU machine (the device tool's `run`): the GPU speed of both presets, then training
# further from the shipped weights on the kinds bufferx misses most (objects, CAD, low overlap), resumable across
# calls, then the per-kind validation of the new weights beside the shipped ones.
#
#   bash scripts/device_session.sh prepare        # here, once: 3 moved shared pairs into device/ (git-ignored)
#   run(command="bash scripts/device_session.sh", carry=["device"], timeout_s=590)     # there
#   MINUTES=1 PAIRS=2 STEPS=4 WORKERS=1 OUT=/tmp/device-out bash scripts/device_session.sh   # the same, tried here
#
# What comes back under $OUT: env.txt, speed.md (+ speed.err), train.log, checkpoint.pt, and weights.pt with
# by_kind.md once the training has finished. To resume in the next call, copy checkpoint.pt into device/: the
# training cache is rebuilt there from the same seed, so the checkpoint fits it. Knobs (environment): MINUTES of
# training (default 5: the call's 10 minutes also hold the machine's start, the speed run and the validation),
# PAIRS simulated pairs (330), STEPS descriptor steps (6000; CostNet a fifth of them), WORKERS simulating
# processes (all cores but two), PYTHON (python3). The GPU image has torch, numba, onnxruntime and SciPy; bufferx
# runs from src/ without an install (kiss-matcher is needed by no step here).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
python="${PYTHON:-python3}"

if [[ "${1:-}" == prepare ]]; then
  csv="${2:-runs/moved/seed0/pairs.csv}"
  [[ -f "$csv" ]] || { echo "no $csv: python ../shared/tools/move_pairs.py ../shared/data/pairs.csv runs/moved/seed0 --seed 0" >&2; exit 2; }
  mkdir -p device/pairs
  grep -qx "/device/" .git/info/exclude 2>/dev/null || echo "/device/" >> .git/info/exclude
  "$python" - "$csv" device/pairs <<'PY'
import csv, shutil, sys
from pathlib import Path
source_csv, folder = Path(sys.argv[1]), Path(sys.argv[2])
wanted = {"rgbd_3dm_redkitchen_4_to_0", "outdoor_lidar_kitti00_000010_to_000000", "hetero_croon_real_173137_left_to_top"}
with open(source_csv, newline="") as handle:
    rows = [row for row in csv.DictReader(handle) if row["case_id"] in wanted]
    fields = list(rows[0].keys()) if rows else []
for row in rows:
    for side in ("source", "target"):
        path = (source_csv.parent / row[side]).resolve()
        copy = f"{row['case_id']}_{side}{''.join(path.suffixes)}"
        shutil.copyfile(path, folder / copy)
        row[side] = copy
with open(folder / "pairs.csv", "w", newline="") as handle:
    writer = csv.DictWriter(handle, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
print(f"{len(rows)} pairs in {folder} ({sum(f.stat().st_size for f in folder.iterdir()) / 2**20:.1f} MiB)")
PY
  exit 0
fi

out="${OUT:-runs/device}"
minutes="${MINUTES:-5}" pairs="${PAIRS:-330}" steps="${STEPS:-6000}"
workers="${WORKERS:-$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))}"
work=runs/device-train
mkdir -p "$out" "$work"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
{ nvidia-smi -L 2>&1 || echo "no nvidia-smi"; nproc
  "$python" -c "import torch, numba, onnxruntime, scipy; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), 'numba', numba.__version__, 'ort', onnxruntime.__version__)"
} > "$out/env.txt" 2>&1
cat "$out/env.txt"

# 1. both presets on the GPU, the pairs carried in device/pairs (benchmarks/speed.py; about 2 minutes)
if [[ -f device/pairs/pairs.csv ]]; then
  timeout 240 "$python" benchmarks/speed.py --csv device/pairs/pairs.csv --pairs all --methods bufferx,bufferx-lite \
      --repeats 3 > "$out/speed.md" 2> "$out/speed.err" || echo "speed run failed or timed out: see speed.err"
  cat "$out/speed.md"
fi

# 2. training further from the shipped weights (docs/TRAINING.md), checkpointed, stopped after $minutes
[[ -f device/checkpoint.pt ]] && cp device/checkpoint.pt "$work/checkpoint.pt"
set +e
"$python" -m bufferx.tools.cli train --init shipped --lr 3e-4 --seed 1 --pairs "$pairs" \
    --kinds object,cad,low_overlap,object,cad,low_overlap,handheld,rig,rgbd,indoor_lidar,outdoor_lidar,solid_state,hetero \
    --steps-descriptor "$steps" --steps-yaw $(( steps / 5 > 0 ? steps / 5 : 1 )) --lr-halve-every $(( steps / 2 > 0 ? steps / 2 : 1 )) \
    --workers "$workers" --workdir "$work" --out "$work/weights.pt" --max-minutes "$minutes" --device auto 2>&1 \
    | tee "$out/train.log"
set -e
[[ -f "$work/checkpoint.pt" ]] && cp "$work/checkpoint.pt" "$out/checkpoint.pt"

# 3. the per-kind validation (held-out seed 9) of the finished weights beside the shipped ones
if [[ -f "$work/weights.pt" ]]; then
  cp "$work/weights.pt" "$out/weights.pt"
  "$python" benchmarks/descriptor_by_kind.py --weights shipped --weights "$out/weights.pt" --pairs-per-kind "${VALIDATION_PAIRS:-4}" \
      > "$out/by_kind.md" 2> "$out/by_kind.err" && cat "$out/by_kind.md"
else
  echo "training not finished: bring $out/checkpoint.pt back into device/ and call again"
fi
