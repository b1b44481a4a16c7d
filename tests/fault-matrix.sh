#!/bin/sh
# The stop guarantee under load: runs the fault tests TRIALS times under each of LOADS (idle, or
# stress-ng with a CPU stressor per core and a memory stressor) and each realtime setting (off,
# or the embedded [realtime] settings: SCHED_FIFO 40 and mlockall), and prints per scenario the
# worst time from the supervisor's threshold (or, for the policy's NaN, from the fault) to zero
# wheel speed. Needs stress-ng (Debian: apt-get install stress-ng) and, for the realtime settings,
# root or CAP_SYS_NICE and CAP_IPC_LOCK. From the repository root:
#   tests/fault-matrix.sh [TRIALS] [LOADS] [REALTIME]     (defaults: 20 "idle stress" "off on")
set -eu
trials=${1:-20}
loads=${2:-idle stress}
realtimes=${3:-off on}
out=target/fault-matrix
mkdir -p "$out"
cargo build --release -p sonicd --tests --bins >/dev/null
run() { # $1 = log
    for i in $(seq "$trials"); do
        cargo test --release -p sonicd --test faults --test node_faults -- --nocapture \
            --test-threads 1 2>&1 | grep -E "after the (supervisor's )?threshold|test result: FAILED" >>"$1" || true
        cargo test --release -p sonicd --test daemon_e2e nan -- --nocapture 2>&1 |
            grep -E "policy NaN|test result: FAILED" >>"$1" || true
    done
}
for load in $loads; do
    for rt in $realtimes; do
        log="$out/$load-realtime-$rt.log"
        : >"$log"
        stress=""
        if [ "$load" = stress ]; then
            stress-ng --cpu "$(nproc)" --vm 1 --vm-bytes 25% --quiet &
            stress=$!
        fi
        SONICD_TEST_REALTIME=$([ "$rt" = on ] && echo 1 || echo 0) run "$log"
        [ -n "$stress" ] && kill "$stress" && wait "$stress" 2>/dev/null || true
        echo "== load $load, realtime $rt: $trials trials; worst ms from the fault and from the threshold to zero"
        sed -E 's/^test [^ ]+ \.\.\. //;
                s/^(node fault: )?(.*): zero wheels at the board (-?[0-9.]+) ms after the fault, (-?[0-9.]+) ms after the.*/\2|\3|\4/;
                s/^policy NaN: zero wheels (-?[0-9.]+) ms after the fault/policy NaN|\1|/' "$log" |
            awk -F'|' '/FAILED/ { failed++; next }
                 { if (!($1 in n) || $2 > f[$1]) f[$1] = $2;
                   if ($3 != "" && (!($1 in t) || $3 > t[$1])) t[$1] = $3; n[$1]++ }
                 END { for (k in n) printf "%-24s %8.1f %8s  (%d)\n", k, f[k], (k in t) ? sprintf("%.1f", t[k]) : "-", n[k];
                       if (failed) printf "FAILED test runs: %d\n", failed }' | sort
    done
done
