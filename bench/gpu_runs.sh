#!/usr/bin/env bash
# The GPU runs that bench/results still lacks (docs/reproduce.md, "Runs that would extend the
# results"), in stages sized for one 10-minute call each. Every stage writes into copies of the
# committed results files under $OUT, so a stage cut short leaves the committed files as they were;
# merge the new sections back with bench/report.py's section markers.
#
#   OUT=<folder> CT=<ct.nii.gz> LABELS=<labels.nii.gz> bash bench/gpu_runs.sh STAGE...
#
# Stages:
#   check    the CUDA tests (every GPU registration result comes from the device loop they check)
#   speed    bench.register_speed on the current device loop
#   train    bench.patient_initializer at 128^3 for both ranges side by side on the one GPU (each
#            at most TRAIN_SECONDS, default 280, so both finish inside 5 minutes of a shared GPU),
#            with bench.dicom_cli beside them (its initializer fitted for DICOM_FIT_SECONDS, default
#            200); checkpoints go to $CKPT (default /tmp/patient)
#   realism  bench.realism at 500 cases, full level, from the starts $STARTS (default: zero near
#            patient, the last from $CKPT's checkpoints) with the estimators $ESTIMATORS (default:
#            paper default refine best-of); the ranges $REALISM_RANGES (default: extended gao)
#            side by side
# Each stage runs under a deadline (seconds, env DEADLINE, default 560) so its reports are written
# before the call ends.
# Exit status: 2 for an unknown stage or no GPU, 1 when a stage failed (a missing CT among them; all
# stages still run).
set -uo pipefail
[ "$#" -gt 0 ] || { echo "usage: OUT=<folder> bash bench/gpu_runs.sh check|speed|train|realism ..." >&2; exit 2; }
for stage in "$@"; do
  case "$stage" in
    check|speed|train|realism) ;;
    *) echo "bench/gpu_runs.sh: unknown stage '$stage' (check, speed, train, realism)" >&2; exit 2 ;;
  esac
done
: "${OUT:?set OUT to the folder the results copies go to}"
CT="${CT:-../shared/data/pelvis-ct/example_ct.nii.gz}"
LABELS="${LABELS:-../shared/data/pelvis-ct/example_seg_fast_force_split.nii.gz}"
CKPT="${CKPT:-/tmp/patient}"
DEADLINE="${DEADLINE:-560}"
TRAIN_SECONDS="${TRAIN_SECONDS:-280}"
STARTS="${STARTS:-zero near patient}"
ESTIMATORS="${ESTIMATORS:-paper default refine best-of}"
REALISM_RANGES="${REALISM_RANGES:-extended gao}"
DICOM_FIT_SECONDS="${DICOM_FIT_SECONDS:-200}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'bench/gpu_runs.sh: no CUDA GPU')" || exit 2
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader

copy_results() {  # copy_results FOLDER FILE...: the committed results files the stage writes into
  local folder="$1"; shift
  mkdir -p "$folder"
  for name in "$@"; do cp "bench/results/$name" "$folder/"; done
}

require_ct() {  # the CT and its labels, for the stages that read them
  local path
  for path in "$CT" "$LABELS"; do
    [ -f "$path" ] || { echo "bench/gpu_runs.sh: no such file: $path" >&2; return 2; }
  done
}

wait_all() {  # wait_all PID...: wait for each job; the status is the last non-zero exit among them
  local pid rc worst=0
  for pid in "$@"; do wait "$pid"; rc=$?; echo "pid $pid: exit $rc"; [ "$rc" -eq 0 ] || worst=$rc; done
  return "$worst"
}

patient_checkpoint() {  # patient_checkpoint RANGE: the checkpoint the train stage wrote for RANGE
  ls "$CKPT/$1"/initializer-1-"$1"-ct*.safetensors 2>/dev/null | head -n 1
}

stage_check() {
  local rc skip=()
  # The trace tests need rerun, which a GPU machine without a package registry may lack.
  python -c "import rerun" 2>/dev/null || { skip=(--ignore tests/test_trace.py); echo "rerun missing: tests/test_trace.py left out"; }
  timeout "$DEADLINE" python -m pytest -q -m cuda -p no:cacheprovider --durations=10 "${skip[@]}" tests \
    > "$OUT/cuda_tests.txt" 2>&1
  rc=$?; echo "cuda tests: exit $rc"; tail -n 5 "$OUT/cuda_tests.txt"; return "$rc"
}

stage_speed() {
  copy_results "$OUT" register_speed.md
  local rc
  timeout "$DEADLINE" python -m bench.register_speed --out "$OUT/register_speed.md" > "$OUT/register_speed.log" 2>&1
  rc=$?; echo "register_speed: exit $rc"; tail -n 3 "$OUT/register_speed.log"; return "$rc"
}

stage_train() {
  local range rc pids=()
  require_ct || return
  for range in gao extended; do
    copy_results "$OUT/train_$range" patient_initializer.md
    OMP_NUM_THREADS=6 timeout "$DEADLINE" python -m bench.patient_initializer --ct "$CT" --ct-labels "$LABELS" \
      --ranges "$range" --inits cohort --time-budget "$TRAIN_SECONDS" --checkpoint-dir "$CKPT/$range" \
      --out "$OUT/train_$range/patient_initializer.md" > "$OUT/train_$range.log" 2>&1 &
    pids+=($!)
  done
  copy_results "$OUT/dicom" dicom_cli.md
  OMP_NUM_THREADS=4 timeout "$DEADLINE" python -m bench.dicom_cli --device cuda --ct "$CT" --fit-seconds "$DICOM_FIT_SECONDS" \
    --cases 8 --methods xray intensity --out "$OUT/dicom/dicom_cli.md" > "$OUT/dicom.log" 2>&1 &
  pids+=($!)
  wait_all "${pids[@]}"; rc=$?
  for range in gao extended; do tail -n 3 "$OUT/train_$range.log"; cp "$(patient_checkpoint "$range")" "$OUT/" 2>/dev/null; done
  tail -n 3 "$OUT/dicom.log"; return "$rc"
}

stage_realism() {
  local range checkpoint patient rc pids=()
  local -A checkpoints=()  # range -> its patient checkpoint, when the starts include "patient"
  require_ct || return
  if [[ " $STARTS " == *" patient "* ]]; then  # every range's checkpoint before any job starts
    for range in $REALISM_RANGES; do
      checkpoint="$(patient_checkpoint "$range")"
      [ -n "$checkpoint" ] || {
        echo "no patient checkpoint for $range under $CKPT: run the train stage first" >&2; return 2; }
      checkpoints[$range]="$checkpoint"
    done
  fi
  for range in $REALISM_RANGES; do
    patient=()
    [ -z "${checkpoints[$range]:-}" ] || patient=(--patient-checkpoint "$range=${checkpoints[$range]}")
    copy_results "$OUT/realism_$range" realism.md
    OMP_NUM_THREADS=8 timeout "$DEADLINE" python -m bench.realism --device cuda --ranges "$range" --cases 500 \
      --batch 500 --levels full --starts $STARTS --estimators $ESTIMATORS \
      "${patient[@]}" --ct "$CT" --ct-labels "$LABELS" \
      --out "$OUT/realism_$range/realism.md" > "$OUT/realism_$range.log" 2>&1 &
    pids+=($!)
  done
  wait_all "${pids[@]}"; rc=$?
  for range in $REALISM_RANGES; do tail -n 3 "$OUT/realism_$range.log"; done
  return "$rc"
}

failed=0
for stage in "$@"; do
  echo "== $stage"
  "stage_$stage" || { echo "bench/gpu_runs.sh: stage $stage failed" >&2; failed=1; }
done
exit "$failed"
