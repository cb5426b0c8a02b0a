#!/usr/bin/env bash
# The measurements behind BENCHMARKS.md's "Sharded map builds (issue #16)", on this machine:
#   1. extraction and matching throughput with 1 and 2 workers (array tasks of one thread),
#      on the joint map of the four shared scenes;
#   2. each stage's time against the scene's size: the one-process build of each shared
#      scene and of their joint map (build report, --threads 2);
#   3. the reduce's peak memory against observations, on synthetic streets
#      (tools/hfmap/examples/reduce_synthetic.rs) under /usr/bin/time -v.
#
#   bash tools/cluster/scaling.sh OUT_DIR        # hfmap and the example built in target/debug
#
# PARTS (default "1 2 3") picks the measurements; REPEATS (default 3) how many times part 1
# alternates 1 and 2 workers (the machine is shared: alternating spreads the others' load).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:?usage: scaling.sh OUT_DIR}
target=${CARGO_TARGET_DIR:-$root/target}
hfmap=$target/debug/hfmap
synthetic=$target/debug/examples/reduce_synthetic
data=$root/../shared/datasets
scenes=(strecha/Herz-Jesus-P8 strecha/fountain-P11 middlebury/dinoSparseRing middlebury/templeSparseRing)
model=$root/models/hfnet-fp32.onnx
mkdir -p "$out"
export RUST_LOG=info
{
  echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2-), $(nproc) cores"
  echo "load before: $(cut -d' ' -f1-3 /proc/loadavg)"
} | tee "$out/machine.txt"

parts=${PARTS:-1 2 3}
has() { [[ " $parts " == *" $1 "* ]]; }
joint=()
for s in "${scenes[@]}"; do joint+=(--dataset "$data/$s"); done

# 1. Workers: the same plan, shards run one after the other (1 worker) or side by side (2).
for rep in $(seq "${REPEATS:-3}"); do
for workers in 1 2; do
  has 1 || continue
  run=$out/workers-$workers-$rep
  rm -rf "$run"
  "$hfmap" stage plan "${joint[@]}" --model "$model" --no-progress --out "$run/map.hfmap" \
    --run "$run" --extract-shards 2 --match-shards 2 2>/dev/null
  for stage in extract match; do
    [ "$stage" = match ] && "$hfmap" stage pairs --run "$run" 2>>"$run/log"
    t0=$(date +%s.%N)
    if [ "$workers" = 1 ]; then
      for i in 0 1; do "$hfmap" stage "$stage" --run "$run" --shard "$i/2" --threads 1 2>>"$run/log"; done
    else
      pids=()
      for i in 0 1; do "$hfmap" stage "$stage" --run "$run" --shard "$i/2" --threads 1 2>>"$run/log" & pids+=($!); done
      for p in "${pids[@]}"; do wait "$p"; done
    fi
    t1=$(date +%s.%N)
    echo "rep $rep workers $workers $stage $(echo "$t1 - $t0" | bc) s (load $(cut -d' ' -f1 /proc/loadavg))" | tee -a "$out/workers.txt"
  done
  "$hfmap" stage reduce --run "$run" --threads 1 2>>"$run/log"
  grep -E "extracted|verified within" "$run/log" >>"$out/workers.txt" || true
done
done

# 2. Stage times against size.
for s in "${scenes[@]}" joint; do
  has 2 || continue
  name=${s##*/}
  if [ "$s" = joint ]; then args=("${joint[@]}"); else args=(--dataset "$data/$s"); fi
  "$hfmap" build "${args[@]}" --model "$model" --no-progress --threads 2 \
    --out "$out/size-$name.hfmap" 2>"$out/size-$name.log"
  python3 - "$out/size-$name.hfmap.report.toml" "$name" <<'PY' | tee -a "$out/sizes.txt"
import sys, tomllib
r = tomllib.load(open(sys.argv[1], "rb"))
s = r["seconds"]
kp = sum(i["keypoints"] for i in r["images"]); obs = sum(i["observations"] for i in r["images"])
print(f'{sys.argv[2]:18} images {len(r["images"]):3} keypoints {kp:6} pairs {r["pairs"]:4} '
      f'verified {r["verified_matches"]:6} points {r["points"]:6} obs {obs:6} | '
      f'extract {s["extraction"]:.2f} match {s["matching"]:.2f} tracks {s["tracks"]:.3f} '
      f'tri {s["triangulation"]:.3f} write {s["writing"]:.3f} total {s["total"]:.2f}')
PY
done

# 3. The reduce's memory against observations (2000 keypoints of D = 256 per image).
# The last one has a quarter of the observations per keypoint, to tell the two apart.
for spec in "250 120000" "500 240000" "1000 480000" "2000 960000" "1000 120000"; do
  has 3 || continue
  read -r images points <<<"$spec"
  for reduce in 0 1; do
    /usr/bin/time -v "$synthetic" --images "$images" --keypoints 2000 --points "$points" \
      --track 5 --dim 256 --reduce "$reduce" --model "$model" --out "$out/synthetic.hfmap" \
      >"$out/syn-$images-$reduce.txt" 2>&1
    rss=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$out/syn-$images-$reduce.txt")
    wall=$(sed -n 's/.*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$out/syn-$images-$reduce.txt")
    echo "synthetic images $images points $points reduce $reduce: peak RSS $((rss / 1024)) MiB, wall $wall; $(grep -h '^synthetic scene\|^reduce:' "$out/syn-$images-$reduce.txt" | tr '\n' ' ')" | tee -a "$out/reduce.txt"
  done
  rm -f "$out/synthetic.hfmap"
done
echo "load after: $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$out/machine.txt"
