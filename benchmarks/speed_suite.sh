#!/usr/bin/env bash
# Every speed figure of BENCHMARKS.md "Speed" in one run, on the AVX2 path and natively; nothing else may run.
#
#   benchmarks/speed_suite.sh [CSV] [OUT_DIR]       # CSV: runs/moved/seed0/pairs.csv (move_pairs.py --seed 0)
#
# Writes one log per figure under OUT_DIR (runs/speed) and prints them; about 40 minutes on 2 cores (BEFORE: 15 more).
# BEFORE=DIR (a checkout of an earlier commit, e.g. a `git worktree`) also times its stages in the same run,
# alternating with this tree's.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
csv="$(realpath "${1:-runs/moved/seed0/pairs.csv}")"  # absolute: the BEFORE tree runs from its own folder
out="${2:-runs/speed}"
python="${PYTHON:-$root/.venv/bin/python}"
three="rgbd_3dm_redkitchen_4_to_0,hetero_croon_real_173137_left_to_top,outdoor_lidar_kitti00_000010_to_000000"
mkdir -p "$out"
lscpu | grep -E "Model name|^CPU\(s\)" > "$out/cpu.txt"
for path in avx2 native; do
  if [[ $path == avx2 ]]; then export ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2;
  else unset ONEDNN_MAX_CPU_ISA ATEN_CPU_CAPABILITY; fi
  "$python" "$root/benchmarks/speed.py" --csv "$csv" --pairs "$three" --methods bufferx-lite,kiss-matcher \
      --repeats 3 > "$out/lite-kiss-$path.md"
  "$python" "$root/benchmarks/speed.py" --csv "$csv" --pairs all --methods bufferx,fpfh-ransac \
      --repeats 3 > "$out/default-fpfh-$path.md"
  "$python" "$root/benchmarks/cli_wall.py" --csv "$csv" --presets default,lite > "$out/cli-$path.md"
done
export ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2
"$python" "$root/benchmarks/stages.py" --csv "$csv" --presets default,lite --repeats 3 > "$out/stages-avx2.md"
if [[ -n "${BEFORE:-}" ]]; then
  # the two trees alternate, three rounds at 2 threads: the machine's drift falls on both alike
  for round in 1 2 3; do
    "$python" "$root/benchmarks/stages.py" --csv "$csv" --threads 2 --repeats 3 > "$out/stages-avx2-now-$round.md"
    (cd "$BEFORE" && PYTHONPATH="$BEFORE/src" "$python" "$BEFORE/benchmarks/stages.py" --csv "$csv" \
        --threads 2 --repeats 3) > "$out/stages-avx2-before-$round.md"
  done
fi
"$python" -X importtime -c "import bufferx.api" 2> "$out/importtime.txt"
head -n 100 "$out"/*.md
