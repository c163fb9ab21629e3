#!/usr/bin/env bash
# Train-step and inference throughput of lieposenet beside PyTorch, same machine, same run,
# over the grid of issue 7 (or one row), printing a Markdown table with ratios.
#   bash benches/train_step_vs_torch.sh                 # the whole grid
#   bash benches/train_step_vs_torch.sh H W BATCH THREADS [ARCH]   # one row
# Env: REPS (alternating rounds per row, default 1; the table shows the best of them, and each
#      round's own ratio with their median),
#      STEPS (timed steps per run, default 5), PY (a python with torch; default: .venv-torch,
#      created when missing), PRECISION (fp32, the default, or bf16: ours with --precision bf16,
#      PyTorch under torch.autocast("cpu", bfloat16) with channels_last, its fastest CPU mode).
# The table's first line names the kernel path each engine ran: ours from its JSON, PyTorch's
# convolution implementations from ONEDNN_VERBOSE on one small step.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=$(bash benches/torch_venv.sh)
REPS=${REPS:-1}; STEPS=${STEPS:-5}; PRECISION=${PRECISION:-fp32}
if [ $# -ge 4 ]; then
  ROWS=("$1 $2 $3 $4 ${5:-resnet34}")
else
  ROWS=("64 85 32 2 resnet34" "128 171 32 2 resnet34" "256 341 16 2 resnet34" "128 171 32 1 resnet34")
fi
cargo build --release -q
CPU=$(lscpu | sed -n 's/^Model name: *//p')
OUT=$(mktemp)
for row in "${ROWS[@]}"; do
  read -r H W B T ARCH <<<"$row"
  for _ in $(seq "$REPS"); do
    # Alternate engines so slow drifts of a shared machine hit both alike.
    o=$(./target/release/lieposenet bench --size "$H" "$W" --batch "$B" --threads "$T" --arch "$ARCH" --steps "$STEPS" --precision "$PRECISION")
    t=$("$PY" benches/torch_step.py --size "$H" "$W" --batch "$B" --threads "$T" --arch "$ARCH" --steps "$STEPS" --precision "$PRECISION")
    echo "$row|$o|$t" >>"$OUT"
    echo "  $row: ours $o" >&2
    echo "  $row: torch $t" >&2
  done
done
ONEDNN=$(ONEDNN_VERBOSE=1 "$PY" benches/torch_step.py --size 32 43 --batch 2 --steps 1 --warmup 0 --precision "$PRECISION" |
  grep -E '^onednn_verbose.*,convolution,' | cut -d, -f7 | sort | uniq -c | sort -rn | awk '{printf "%s%s×%s", (NR > 1 ? ", " : ""), $1, $2}')
"$PY" - "$OUT" "$CPU" "$ONEDNN" <<'PYEOF'
import json, sys, collections, statistics
rows = collections.OrderedDict()
for line in open(sys.argv[1]):
    key, o, t = line.rstrip("\n").split("|")
    rows.setdefault(key, []).append((json.loads(o), json.loads(t)))
last_o, last_t = json.loads(line.split('|')[1]), json.loads(line.split('|')[2])
print(f"CPU: {sys.argv[2]}; PyTorch {last_t['torch']}; ours {last_o.get('precision', 'fp32')}, PyTorch {last_t.get('precision', 'fp32')} (oneDNN convolutions: {sys.argv[3] or 'none seen'})")
print()
print("| input, batch, threads | train img/s ours / PyTorch | ratio | inference img/s ours / PyTorch | ratio | peak RSS ours / PyTorch | rounds' ratios train / inference (median) |")
print("|---|---|---|---|---|---|---|")
for key, runs in rows.items():
    h, w, b, t, arch = key.split()
    best = lambda eng, k: max(r[eng][k] for r in runs)
    ot, tt = best(0, "train_img_s"), best(1, "train_img_s")
    oi, ti = best(0, "infer_img_s"), best(1, "infer_img_s")
    om = min(r[0]["peak_rss_mb"] for r in runs)
    tm = min(r[1]["peak_rss_mb"] for r in runs)
    # Each round's own ratio (ours against the PyTorch run right after it): on a noisy host
    # their median is steadier than best against best.
    rt = [r[0]["train_img_s"] / r[1]["train_img_s"] for r in runs]
    ri = [r[0]["infer_img_s"] / r[1]["infer_img_s"] for r in runs]
    rounds = f"{', '.join(f'{x:.2f}' for x in rt)} / {', '.join(f'{x:.2f}' for x in ri)} ({statistics.median(rt):.2f}× / {statistics.median(ri):.2f}×)"
    print(f"| {h}×{w}, {b}, {t} | {ot:.2f} / {tt:.2f} | {ot / tt:.2f}× | {oi:.1f} / {ti:.1f} | {oi / ti:.2f}× | {om:.0f} / {tm:.0f} MB | {rounds} |")
PYEOF
rm -f "$OUT"
