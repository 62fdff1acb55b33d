#!/usr/bin/env bash
# Long fuzz runs of every parser that reads outside bytes (cargo fuzz, libFuzzer, nightly).
#
#   tools/fuzz.sh [--seconds N] [--targets a,b,...] [--merge]
#
# Runs each target (default: all of fuzz/fuzz_targets/) for N seconds (default 60) at the
# lowest CPU priority, one process each, with fuzz/corpus/<target> as the seed corpus. New
# inputs go to a work corpus ($FUZZ_WORK/<target>, default fuzz/target/work), never into the
# committed corpus; --merge then minimises work + committed corpus back into
# fuzz/corpus/<target> (libFuzzer -merge=1: only inputs that add coverage are kept).
# A crash leaves its input in fuzz/artifacts/<target>/ and stops that target: copy it into
# fuzz/regressions/<target>/ with the fix, where the stable suite replays it
# (tests/integration/fuzz_corpus.rs; CI runs that, not this script). The last line of each
# target's log (libFuzzer's "#N ... cov: ... exec/s") is printed as the summary.
#
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`).
set -euo pipefail
cd "$(dirname "$0")/../fuzz"

seconds=60
targets=""
merge=0
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds) seconds="$2"; shift 2 ;;
        --targets) targets="${2//,/ }"; shift 2 ;;
        --merge) merge=1; shift ;;
        *) echo "usage: tools/fuzz.sh [--seconds N] [--targets a,b] [--merge]" >&2; exit 2 ;;
    esac
done
if [ -z "$targets" ]; then
    targets=$(ls fuzz_targets | sed 's/\.rs$//')
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    echo "tools/fuzz.sh: needs nightly and cargo-fuzz: rustup toolchain install nightly; cargo install cargo-fuzz" >&2
    exit 1
fi

work="${FUZZ_WORK:-$PWD/target/work}"
logs="$work/logs"
mkdir -p "$logs"
nice -n 10 cargo +nightly fuzz build -O
bin_dir="${CARGO_TARGET_DIR:-$PWD/target}/x86_64-unknown-linux-gnu/release"

status=0
for t in $targets; do
    mkdir -p "$work/$t" "corpus/$t" "artifacts/$t"
    log="$logs/$t.log"
    start=$(date +%s)
    # -timeout: an input that takes 10 s is a hang; -rss_limit_mb: the default, stated.
    # -malloc_limit_mb above it: the mcap crate (0.26, through binrw) reserves a string's
    # declared length (up to 4 GiB) before reading it; the reservation is never touched and
    # the read then fails with an error (fuzz/README.md, "Open"), so only RSS is limited to 2 GiB.
    if ! nice -n 19 "$bin_dir/$t" "$work/$t" "corpus/$t" \
        -artifact_prefix="artifacts/$t/" -max_total_time="$seconds" -timeout=10 \
        -rss_limit_mb=2048 -malloc_limit_mb=4400 -print_final_stats=1 >"$log" 2>&1; then
        echo "$t: FAILED (see $log and artifacts/$t/)"
        status=1
    fi
    end=$(date +%s)
    last=$(grep -E '^#[0-9]+' "$log" | tail -1 || true)
    echo "$t: $((end - start)) s: $last"
    if [ "$merge" = 1 ]; then
        fresh=$(mktemp -d)
        nice -n 19 "$bin_dir/$t" -merge=1 "$fresh" "corpus/$t" "$work/$t" >"$logs/$t.merge.log" 2>&1
        # Seeds stay under their names (the suite checks they exist); the rest is replaced by
        # the merged set, whose files libFuzzer names by their SHA-1, less copies of seeds.
        seeds=$(find "corpus/$t" -type f -name 'seed-*' -exec sha1sum {} + | cut -d' ' -f1)
        find "corpus/$t" -type f ! -name 'seed-*' -delete
        for f in "$fresh"/*; do
            [ -e "$f" ] || continue
            grep -qx "$(basename "$f")" <<<"$seeds" || cp "$f" "corpus/$t/"
        done
        rm -rf "$fresh"
        echo "$t: corpus $(ls "corpus/$t" | wc -l) files, $(du -sh "corpus/$t" | cut -f1)"
    fi
done
exit $status
