#!/usr/bin/env bash
# Per-layer convolution times, lieposenet beside PyTorch, same machine, same run.
#   bash benches/layers_vs_torch.sh [H W BATCH THREADS]   (default 128 171 32 2)
# PRECISION=bf16: ours with --precision bf16 (its per-layer choice in the algorithm column),
# PyTorch's convolutions on bf16 channels_last operands (what its autocast runs).
set -euo pipefail
cd "$(dirname "$0")/.."
H=${1:-128}; W=${2:-171}; B=${3:-32}; T=${4:-2}; PRECISION=${PRECISION:-fp32}
PY=$(bash benches/torch_venv.sh)
cargo build --release -q
lscpu | sed -n 's/^Model name: *//p'
./target/release/lieposenet bench --layers --size "$H" "$W" --batch "$B" --threads "$T" --steps 5 --precision "$PRECISION" > target/layers_ours.jsonl
"$PY" benches/torch_layers.py target/layers_ours.jsonl --threads "$T" --precision "$PRECISION"
