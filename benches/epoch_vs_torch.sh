#!/usr/bin/env bash
# One real training epoch, lieposenet beside PyTorch (DataLoader, same threads), on a
# 7-Scenes-sized synthetic scene rendered once into runs/synth-epoch-* (640×480 PNG frames).
#   bash benches/epoch_vs_torch.sh [FRAMES_PER_SEQUENCE BATCH THREADS MAX_STEPS]
#   (default 2000 16 2 all: 2 training sequences, 4000 training frames as in 7-Scenes)
# MAX_STEPS times only the first steps of the epoch and extrapolates (says so in the JSON).
# A Cambridge-like scene instead: SIZE="1920 1080" FORMAT=cambridge JPEG=90 (frames of that
# size, in that layout, as JPEG of that quality).
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${1:-2000}; B=${2:-16}; T=${3:-2}; MAX=${4:-}
PY=$(bash benches/torch_venv.sh)
cargo build --release -q
read -r W H <<<"${SIZE:-640 480}"
FORMAT=${FORMAT:-7scenes}
SYNTH=(--format "$FORMAT"); [ -n "${JPEG:-}" ] && SYNTH+=(--jpeg "$JPEG")
DIR=runs/synth-epoch-$FRAMES-${W}x$H-$FORMAT${JPEG:+-jpeg$JPEG}
[ -f "$DIR/done" ] || { ./target/release/lieposenet synth --out "$DIR" --width "$W" --height "$H" --train-seqs 2 --test-seqs 1 --frames "$FRAMES" "${SYNTH[@]}" && touch "$DIR/done"; }
lscpu | sed -n 's/^Model name: *//p'
EXTRA=(); [ -n "$MAX" ] && EXTRA=(--max-steps "$MAX")
o=$(./target/release/lieposenet bench --epoch --data "$DIR" --batch "$B" --threads "$T" "${EXTRA[@]}")
t=$(cd benches && "$PY" torch_epoch.py --data "../$DIR" --batch "$B" --threads "$T" "${EXTRA[@]}")
echo "lieposenet: $o"; echo "pytorch:    $t"
"$PY" - "$o" "$t" <<'PYEOF'
import json, sys
o, t = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"| frames | batch | lieposenet min/epoch | PyTorch min/epoch | ratio (PyTorch / ours) |")
print(f"|---|---|---|---|---|")
print(f"| {o['frames']} | {o['batch']} | {o['epoch_minutes']:.2f} | {t['epoch_minutes']:.2f} | {t['epoch_minutes'] / o['epoch_minutes']:.2f}× |")
PYEOF
