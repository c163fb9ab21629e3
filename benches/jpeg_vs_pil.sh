#!/usr/bin/env bash
# JPEG decode + Resize(256) per frame, one thread each, same run: Pillow's
# Image.open(p).convert('RGB') + torchvision transforms.Resize(256), beside ours
# (load_resized_with and DCT-domain scaling, and without it: the full decode), on 1920×1080 and
# 1024×576 frames: a rendered synthetic frame (lieposenet synth), colour noise with a 1/f^1.5
# spectrum, and pink (1/f) noise, each saved by PIL at quality 90 (4:2:0). Prints a Markdown
# table of medians, with how far the scaled output is from the full decode's.
#   bash benches/jpeg_vs_pil.sh
# Env: ROUNDS (alternating rounds, default 3; the table gives the median of the rounds'
#      medians, and as ratio the median of each round's ours / Pillow), REPS (timed calls per frame and round, default 15), PY (a python with torch
#      and torchvision; default: .venv-torch, created when missing).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=$(bash benches/torch_venv.sh)
ROUNDS=${ROUNDS:-3}; REPS=${REPS:-15}
export RAYON_NUM_THREADS=1 OMP_NUM_THREADS=1
cargo build --release -q
cargo bench -q --bench jpeg_decode --no-run 2>/dev/null
DIR=$(mktemp -d)
trap 'rm -rf "$DIR"' EXIT
./target/release/lieposenet synth --out "$DIR/scene" --width 1920 --height 1080 \
  --train-seqs 1 --test-seqs 1 --frames 2 >/dev/null
"$PY" benches/jpeg_pil.py make "$DIR/frames" "$DIR/scene/seq-01/frame-000001.color.png"
FRAMES=("$DIR"/frames/rendered_1920x1080.jpg "$DIR"/frames/noise-f1.5_1920x1080.jpg
  "$DIR"/frames/noise-f1_1920x1080.jpg "$DIR"/frames/rendered_1024x576.jpg
  "$DIR"/frames/noise-f1.5_1024x576.jpg "$DIR"/frames/noise-f1_1024x576.jpg)
CPU=$(lscpu | sed -n 's/^Model name: *//p')
for r in $(seq "$ROUNDS"); do
  # Alternate engines so slow phases of a shared host hit both alike.
  "$PY" benches/jpeg_pil.py time "$REPS" "${FRAMES[@]}" >>"$DIR/pil.jsonl"
  cargo bench -q --bench jpeg_decode -- --reps "$REPS" "${FRAMES[@]}" >>"$DIR/ours.jsonl"
  echo "  round $r of $ROUNDS done" >&2
done
"$PY" - "$DIR/pil.jsonl" "$DIR/ours.jsonl" "$CPU" <<'PYEOF'
import json, os, statistics, sys
pil, ours = {}, {}
for path, into in [(sys.argv[1], pil), (sys.argv[2], ours)]:
    for line in open(path):
        j = json.loads(line)
        into.setdefault(j["frame"], []).append(j)
rounds = next(iter(pil.values()))
print(f"CPU: {sys.argv[3]}; Pillow {rounds[0]['pillow']}, torchvision {rounds[0]['torchvision']}; "
      f"one thread; medians of {len(rounds)} rounds")
print()
print("| frame | size | bytes | PIL + Resize ms | ours, DCT-scaled ms | ratio | ours, full decode ms | ratio | scaled vs full decode, max / mean abs diff |")
print("|---|---|---|---|---|---|---|---|---|")
med = lambda rows, k: statistics.median(r[k] for r in rows)
for f, p in pil.items():
    o = ours[f]
    name, size = os.path.basename(f)[:-4].split("_")
    tp, ts, tf = med(p, "pil_ms"), med(o, "scaled_ms"), med(o, "full_ms")
    assert p[0]["out"] == o[0]["out"], (p[0]["out"], o[0]["out"])
    # Each round's own ratio (ours against the Pillow run just before it): on a shared host
    # their median is steadier than a ratio of medians taken at different moments.
    rs = statistics.median(b["scaled_ms"] / a["pil_ms"] for a, b in zip(p, o))
    rf = statistics.median(b["full_ms"] / a["pil_ms"] for a, b in zip(p, o))
    print(f"| {name} | {size.replace('x', '×')} | {os.path.getsize(f) // 1000} kB | {tp:.2f} | "
          f"{ts:.2f} | {rs:.2f}× | {tf:.2f} | {rf:.2f}× | "
          f"{o[0]['max_diff']} / {o[0]['mean_diff']:.2f} |")
PYEOF
