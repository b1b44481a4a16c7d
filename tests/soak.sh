#!/bin/sh
# The soak: `sonicd --sim` with the built-in ONNX policy and the recorder over EPISODES episodes
# (900 give about 1.07 million control periods), its resident memory sampled every 5 s, then the
# recording replayed. Prints the control periods, the resident memory at 5 s, after the first file
# rotation and at the end, the deadline overruns per stage, and the replay's verdict. From the
# repository root:
#   tests/soak.sh [EPISODES] [SEED]     (defaults: 900 7; files in target/soak)
set -eu
episodes=${1:-900}
seed=${2:-7}
out=target/soak
rm -rf "$out"
mkdir -p "$out"
cargo build --release -p sonicd --bin sonicd >/dev/null
sonicd=target/release/sonicd
"$sonicd" --sim --episodes "$episodes" --seed "$seed" --record "$out/soak.mcap" \
    >"$out/stdout.txt" 2>"$out/stderr.txt" &
pid=$!
start=$(date +%s)
while kill -0 "$pid" 2>/dev/null; do
    rss=$(awk '/^VmRSS/ { print $2 }' "/proc/$pid/status" 2>/dev/null || true)
    [ -n "$rss" ] && echo "$(($(date +%s) - start)) $rss" >>"$out/rss.txt"
    sleep 5
done
wait "$pid"
"$sonicd" replay "$out/soak.mcap" >"$out/replay.txt" 2>&1 || true
cat "$out/stdout.txt"
grep -E "^inputs:" "$out/replay.txt" | sed -E 's/.*, ([0-9]+) clock ticks/control periods: \1/'
# The first rotation: when the first file was finished (its last change).
first=0
[ -f "$out/soak-0001.mcap" ] && first=$(stat -c %Y "$out/soak.mcap")
awk -v start="$start" -v first="$first" '
    NR == 2 { printf "resident memory at %d s: %d kB\n", $1, $2 }
    first > 0 && !after && $1 >= first - start + 5 { after = 1; printf "after the first rotation (%d s): %d kB\n", $1, $2 }
    { last = $0 }
    END { split(last, l, " "); printf "at the end (%d s): %d kB\n", l[1], l[2] }' "$out/rss.txt"
echo "deadline overruns per stage:"
grep "deadline overrun" "$out/stderr.txt" | sed -E 's/.*stage=([a-z-]+).*/\1/' | sort | uniq -c || echo "  none"
tail -n 1 "$out/replay.txt"
