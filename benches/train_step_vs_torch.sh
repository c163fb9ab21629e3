#!/usr/bin/env bash
# Train-step and inference throughput of lieposenet beside PyTorch, same machine, same run.
#   bash benches/train_step_vs_torch.sh [H W BATCH THREADS ARCH]
# Needs a PyTorch venv (see benches/torch_step.py); set PY to its python (default .venv-torch/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
H=${1:-64}; W=${2:-85}; B=${3:-32}; T=${4:-2}; ARCH=${5:-resnet34}
PY=${PY:-.venv-torch/bin/python}
cargo build --release -q
ours=$(./target/release/lieposenet bench --size "$H" "$W" --batch "$B" --threads "$T" --arch "$ARCH" --steps 5)
torch=$("$PY" benches/torch_step.py --size "$H" "$W" --batch "$B" --threads "$T" --arch "$ARCH" --steps 5)
echo "lieposenet: $ours"
echo "pytorch:    $torch"
"$PY" - "$ours" "$torch" <<'PYEOF'
import json, sys
o, t = json.loads(sys.argv[1]), json.loads(sys.argv[2])
for k in ("train_img_s", "infer_img_s"):
    print(f"{k}: lieposenet {o[k]:.2f}  pytorch {t[k]:.2f}  ratio {o[k] / t[k]:.2f}x")
PYEOF
