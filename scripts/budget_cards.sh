#!/usr/bin/env bash
# What each extra minute of a run buys: the card (all six conditions, the 200-trial protocol) of
# a run's intermediate checkpoints, not only of its last (issue 19, "time to quality").
#
# Usage: scripts/budget_cards.sh RUN_DIR OUT_DIR UPDATES... [--bin target/release/gyro-server]
#   e.g. scripts/budget_cards.sh runs/precision-settling/3 runs/budget 25000 50000 75000
#
# A run keeps `checkpoints/step-N/` every checkpoint interval. For each N this makes
# OUT_DIR/RUN-N/ with the run's run.json and that one checkpoint (so it is the run's newest),
# then `gyro-server card --which latest` writes OUT_DIR/cards/NAME-N.{json,md,onnx,step.svg},
# NAME being the run directory's parent and base names (precision-settling-3). Prints, per
# checkpoint, the `report` row: success, MSSE, settling and control variation per sample.
set -euo pipefail
cd "$(dirname "$0")/.."

bin=target/release/gyro-server
args=()
while (($#)); do
    case "$1" in
        --bin) bin="$2"; shift 2 ;;
        *) args+=("$1"); shift ;;
    esac
done
if ((${#args[@]} < 3)); then
    sed -n '5,6p' "$0" >&2
    exit 2
fi
run="${args[0]}" out="${args[1]}"
[[ -f "$run/run.json" ]] || { echo "$run: no run.json (not a run directory)" >&2; exit 1; }
[[ -x "$bin" ]] || { echo "$bin: not built (cargo build --release -p gyro-server)" >&2; exit 1; }
name="$(basename "$(dirname "$(realpath "$run")")")-$(basename "$run")"
mkdir -p "$out/cards"
for updates in "${args[@]:2}"; do
    [[ "$updates" =~ ^[0-9]+$ ]] || { echo "\`$updates\` is not a number of updates" >&2; exit 1; }
    step=$(printf 'step-%09d' "$updates")
    [[ -d "$run/checkpoints/$step" ]] || {
        echo "$run has no checkpoint $step (it has: $(ls "$run/checkpoints" | tr '\n' ' '))" >&2
        exit 1
    }
    dir="$out/$name-$updates"
    rm -rf "$dir"
    mkdir -p "$dir/checkpoints"
    cp "$run/run.json" "$dir/"
    cp -r "$run/checkpoints/$step" "$dir/checkpoints/"
    "$bin" card --checkpoint "$dir" --name "$name-$updates" --which latest --out "$out/cards" >/dev/null
    python3 - "$out/cards/$name-$updates.json" <<'EOF'
import json, sys
card = json.load(open(sys.argv[1]))
for row in card["evaluation"]["rows"]:
    if row["controller"] == card["name"] and row["condition"] == "report":
        r = row["report"]
        t, p = r["theta"], r["phi"]
        print(f"{card['name']}: report {100 * r['success_rate']:.1f} %, "
              f"MSSE {t['msse']:.5f} / {p['msse']:.5f} rad, "
              f"settling {t['settling_time']:.3f} / {p['settling_time']:.3f} s, "
              f"variation {t['u_variation_per_sample']:.4f} / {p['u_variation_per_sample']:.4f} V per sample")
EOF
done
