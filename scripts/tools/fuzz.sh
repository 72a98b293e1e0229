#!/usr/bin/env bash
# Coverage-guided fuzzing of every file parser of stereoflow (cargo-afl + AFL++, stable Rust).
#
#   scripts/tools/fuzz.sh [TARGET|all] [SECONDS]   fuzz TARGET (or every target, one after the other)
#                                                 for SECONDS each (default 1800) or 10^6 executions,
#                                                 whichever comes first; then print the figures
#   scripts/tools/fuzz.sh build                   only build the targets
#   scripts/tools/fuzz.sh seeds                   rewrite fuzz/seeds/ (small files, committed)
#   scripts/tools/fuzz.sh stats [TARGET|all]      print the figures of the last runs
#   scripts/tools/fuzz.sh tmin TARGET FILE OUT    minimise a crashing input
#
# Needs: cargo install cargo-afl (it builds AFL++ on first use: `cargo afl config --build`).
# Runs at nice 19 on one core (one afl-fuzz at a time, not pinned), so the machine's
# other core stays free for builds. Output: fuzz/out/<target>/ (gitignored); an
# earlier run's folder is kept as fuzz/out/<target>.<time>.
# Not run in CI (too long): CI runs the corpus in tests/it/fuzz_regressions.rs.
# Environment: FUZZ_NO_BUILD=1 (fuzz the binaries already built); FUZZ_RESUME=1 (continue
# the last run of a target: its executions and run time add up, -E counts them all);
# FUZZ_EXECS (default 1000000); FUZZ_MEM_MB (default 2048: a bigger allocation fails,
# i.e. counts as a crash); FUZZ_TIMEOUT_MS (default 2000: slower = hang).
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
FUZZ=$ROOT/fuzz
TARGETS=(image pfm exr npy kitti_png safetensors pth calib list config mapping merge_part)
EXECS=${FUZZ_EXECS:-1000000}
MEM=${FUZZ_MEM_MB:-2048}
TMO=${FUZZ_TIMEOUT_MS:-2000}
BIN=$FUZZ/target/release

command -v cargo-afl >/dev/null || { echo "error: cargo-afl not found (cargo install cargo-afl)" >&2; exit 1; }

build() {
    if [[ -n ${FUZZ_NO_BUILD:-} ]]; then return 0; fi
    (cd "$FUZZ" && nice -n 19 cargo afl build --release -j 1 --bins)
}

# AFL++'s shipped dictionaries, if present, plus ours (fuzz/dicts).
afl_dicts() {
    ls -d "$HOME"/.local/share/afl.rs/rustc-*/afl.rs-*/afl/share/afl/dictionaries 2>/dev/null | tail -n 1
}
dict_args() {
    local t=$1 shipped names=() own=()
    shipped=$(afl_dicts)
    case $t in
        image) names=(png jpeg) ;;
        kitti_png) names=(png) ;;
        exr) names=(openexr) ;;
        safetensors | config | merge_part) names=(json) ;;
        mapping) names=(toml) ;;
        pth) names=(zip); own=(pickle) ;;
        pfm | npy | calib | list) own=("$t") ;;
    esac
    for n in "${names[@]}"; do
        [[ -n $shipped && -f $shipped/$n.dict ]] && printf -- '-x\n%s\n' "$shipped/$n.dict"
    done
    for n in "${own[@]}"; do
        [[ -f $FUZZ/dicts/$n.dict ]] && printf -- '-x\n%s\n' "$FUZZ/dicts/$n.dict"
    done
    return 0
}

stat_of() { # stat_of FILE KEY
    awk -F' *: *' -v k="$2" '$1 == k { print $2 }' "$1"
}

stats() {
    printf '%-12s %12s %8s %9s %8s %6s %7s %7s\n' target execs seconds exec/s paths crashes hangs stability
    for t in "$@"; do
        local f=$FUZZ/out/$t/default/fuzzer_stats
        if [[ ! -f $f ]]; then
            printf '%-12s (no run)\n' "$t"
            continue
        fi
        local execs secs
        execs=$(stat_of "$f" execs_done)
        # run_time: fuzzing seconds, summed over resumed runs (AFL++ restores it)
        secs=$(stat_of "$f" run_time)
        [[ -n $secs ]] || secs=$(( $(stat_of "$f" last_update) - $(stat_of "$f" start_time) ))
        printf '%-12s %12s %8s %9s %8s %6s %7s %7s\n' "$t" "$execs" "$secs" \
            "$(awk -v e="$execs" -v s="$secs" 'BEGIN { printf "%.0f", (s > 0 ? e / s : 0) }')" \
            "$(stat_of "$f" corpus_count)" "$(stat_of "$f" saved_crashes)" "$(stat_of "$f" saved_hangs)" \
            "$(stat_of "$f" stability)"
    done
}

fuzz_one() {
    local t=$1 secs=$2 out=$FUZZ/out/$1
    [[ -x $BIN/$t ]] || { echo "error: $BIN/$t not built (scripts/tools/fuzz.sh build)" >&2; exit 1; }
    [[ -d $FUZZ/seeds/$t ]] || { echo "error: no seeds in fuzz/seeds/$t" >&2; exit 1; }
    mkdir -p "$FUZZ/out"
    local input=$FUZZ/seeds/$t
    if [[ -n ${FUZZ_RESUME:-} && -d $out/default ]]; then
        input=-   # go on from the last run's queue; execs and run_time add up
    elif [[ -e $out ]]; then
        mv "$out" "$out.$(date -u +%Y%m%dT%H%M%S)"
    fi
    local dicts=()
    mapfile -t dicts < <(dict_args "$t")
    echo "== $t: up to ${secs}s or $EXECS executions (log: fuzz/out/$t.log)"
    # AFL_NO_AFFINITY: one fuzzer, not pinned, next to builds on the other core.
    AFL_NO_AFFINITY=1 AFL_SKIP_CPUFREQ=1 AFL_NO_UI=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 \
    AFL_IGNORE_SEED_PROBLEMS=1 \
        nice -n 19 cargo afl fuzz -i "$input" -o "$out" -m "$MEM" -t "$TMO" \
        -V "$secs" -E "$EXECS" "${dicts[@]}" -- "$BIN/$t" >"$FUZZ/out/$t.log" 2>&1 || {
        echo "afl-fuzz failed for $t; last lines of fuzz/out/$t.log:" >&2
        tail -n 30 "$FUZZ/out/$t.log" >&2
        return 1
    }
    rm -rf /dev/shm/stereoflow-fuzz-"$t"-* "${TMPDIR:-/tmp}"/stereoflow-fuzz-"$t"-*  # the targets' scratch files
    stats "$t"
    local c
    for c in "$out"/default/crashes/id:* "$out"/default/hangs/id:*; do
        [[ -e $c ]] && echo "  found: ${c#"$ROOT"/}"
    done
    return 0
}

cmd=${1:-all}
case $cmd in
    build) build ;;
    seeds)
        build
        "$BIN/make_seeds" "$ROOT"
        python3 "$FUZZ/make_seeds.py" "$ROOT"
        ;;
    stats)
        what=${2:-all}
        if [[ $what == all ]]; then stats "${TARGETS[@]}"; else stats "$what"; fi
        ;;
    tmin)
        [[ $# -eq 4 ]] || { echo "usage: scripts/tools/fuzz.sh tmin TARGET FILE OUT" >&2; exit 2; }
        nice -n 19 cargo afl tmin -m "$MEM" -t "$TMO" -i "$3" -o "$4" -- "$BIN/$2"
        ;;
    all | image | pfm | exr | npy | kitti_png | safetensors | pth | calib | list | config | mapping | merge_part)
        secs=${2:-1800}
        build
        if [[ $cmd == all ]]; then list=("${TARGETS[@]}"); else list=("$cmd"); fi
        for t in "${list[@]}"; do fuzz_one "$t" "$secs"; done
        echo
        stats "${list[@]}"
        ;;
    *)
        echo "usage: scripts/tools/fuzz.sh [TARGET|all|build|seeds|stats|tmin] [SECONDS]; targets: ${TARGETS[*]}" >&2
        exit 2
        ;;
esac
