#!/usr/bin/env bash
# Runs every fuzz target for $1 seconds (default 60), seeded from the shared data in place, and
# prints one line per target: executions, seconds, crashes (files in artifacts/<target>/).
set -uo pipefail
cd "$(dirname "$0")"
secs="${1:-60}"
shared=../../shared/data
home="${VPR_HOME:-${XDG_DATA_HOME:-$HOME/.local/share}/vpr}"
seeds() {
  case "$1" in
    exif) echo "$shared/lund-exif $shared/tokyo-pair/query" ;;
    image_decode) echo "$shared/sf-toy/database $shared/tokyo-pair/database" ;;
    npy) echo "$shared/ground-truth-only" ;;
    npy_object) echo "$shared/corridor" ;;
    pickle)
      mkdir -p seeds/pickle
      for p in "$home"/sources/*.pth; do [ -f "$p" ] && unzip -p "$p" '*/data.pkl' > "seeds/pickle/$(basename "$p").pkl" 2>/dev/null; done
      echo "seeds/pickle" ;;
    mat5) echo "../crates/dataset/tests/data" ;;
    dataset_import)
      # Real files, each behind the byte that picks its layout.
      mkdir -p seeds/dataset_import
      { printf '\x01'; cat "$shared/gardens-point-mini/gt.csv"; } > seeds/dataset_import/gardens-gt
      { printf '\x02'; head -c 20000 "$shared/ground-truth-only/daejeon520/database.csv"; } > seeds/dataset_import/daejeon-db
      { printf '\x04'; head -c 4000 "$shared/ground-truth-only/daejeon520/database.csv"; printf '\x00'; head -c 2000 "$shared/ground-truth-only/daejeon520/query.csv"; } > seeds/dataset_import/daejeon
      { printf '\x05'; cat "$shared/ground-truth-only/PatchNetVLAD_gt/tokyo247.npz"; } > seeds/dataset_import/tokyo-npz
      echo "seeds/dataset_import" ;;
    index_store)
      # A real index's meta.json and segments (the one the tests build), behind their mode byte.
      mkdir -p seeds/index_store
      for f in ../target/tmp/index-*/index/meta.json; do [ -f "$f" ] && { printf '\x00'; cat "$f"; } > seeds/index_store/meta-$(basename "$(dirname "$(dirname "$f")")"); done
      for f in ../target/tmp/index-*/index/seg-*; do [ -f "$f" ] && { printf '\x01'; head -c 200000 "$f"; } > "seeds/index_store/$(basename "$f")"; done
      echo "seeds/index_store" ;;
    upload)
      # A real multipart form (a shared photo in it) and a raw upload.
      mkdir -p seeds/upload
      { printf 'multipart/form-data; boundary=XyZ\n--XyZ\r\nContent-Disposition: form-data; name="top"\r\n\r\n5\r\n--XyZ\r\nContent-Disposition: form-data; name="image"; filename="q1.jpg"\r\nContent-Type: image/jpeg\r\n\r\n'; head -c 3000 "$shared/sf-toy/queries/q1.jpg"; printf '\r\n--XyZ--\r\n'; } > seeds/upload/form
      { printf 'image/jpeg\n'; head -c 3000 "$shared/sf-toy/queries/q1.jpg"; } > seeds/upload/raw
      echo "seeds/upload" ;;
    *) echo "" ;;
  esac
}
for t in ${TARGETS:-exif image_decode npy npy_object pickle mat5 model index dataset_import index_store upload}; do
  mkdir -p "corpus/$t" "artifacts/$t"
  before=$(ls "artifacts/$t" | wc -l)
  log=$(cargo +nightly fuzz run "$t" "corpus/$t" $(seeds "$t") -- -max_total_time="$secs" -print_final_stats=1 -rss_limit_mb=2048 -max_len=1048576 2>&1)
  execs=$(printf '%s\n' "$log" | grep -oE 'stat::number_of_executed_units: *[0-9]+' | grep -oE '[0-9]+$' | tail -1)
  [ -z "$execs" ] && execs=$(printf '%s\n' "$log" | grep -oE '^#[0-9]+' | tail -1 | tr -d '#')
  after=$(ls "artifacts/$t" | wc -l)
  echo "$t: ${execs:-?} executions in ${secs} s, $((after - before)) new crash file(s)"
  if [ "$after" -gt "$before" ]; then printf '%s\n' "$log" | grep -E 'panicked|ERROR|SUMMARY' | head -5; fi
done
