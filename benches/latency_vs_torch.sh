#!/usr/bin/env bash
# Deployment latency: inference of one image (batch 1, eval mode), ms per image, lieposenet
# beside PyTorch in the same run, at 1 and 2 threads, fp32 and (where the CPU has AVX512-BF16)
# bf16 (PyTorch: autocast + channels_last).
#   bash benches/latency_vs_torch.sh [H W]        (default 256 341)
# Env: REPS (alternating rounds, default 3; the table gives each engine's best), STEPS (timed
# inferences per run, default 20), PY (a python with torch).
set -euo pipefail
cd "$(dirname "$0")/.."
H=${1:-256}; W=${2:-341}; REPS=${REPS:-3}; STEPS=${STEPS:-20}
PY=$(bash benches/torch_venv.sh)
cargo build --release -q
precisions=(fp32)
grep -q avx512_bf16 /proc/cpuinfo && precisions+=(bf16)
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'); $H×$W, batch 1; best of $REPS rounds of $STEPS"
echo
echo "| precision, threads | ours ms / image | PyTorch ms / image | PyTorch / ours |"
echo "|---|---|---|---|"
for P in "${precisions[@]}"; do
  for T in 1 2; do
    bo=1e9; bt=1e9
    for _ in $(seq "$REPS"); do
      o=$(./target/release/lieposenet bench --size "$H" "$W" --batch 1 --threads "$T" --steps "$STEPS" --precision "$P" |
        python3 -c 'import json,sys; print(1000 / json.load(sys.stdin)["infer_img_s"])')
      t=$("$PY" benches/torch_step.py --size "$H" "$W" --batch 1 --threads "$T" --steps "$STEPS" --precision "$P" |
        python3 -c 'import json,sys; print(1000 / json.load(sys.stdin)["infer_img_s"])')
      bo=$(python3 -c "print(min($bo, $o))"); bt=$(python3 -c "print(min($bt, $t))")
    done
    python3 -c "print(f'| $P, $T | {$bo:.1f} | {$bt:.1f} | {$bt / $bo:.2f}× |')"
  done
done
