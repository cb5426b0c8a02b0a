#!/usr/bin/env bash
# Cross-compiled benchmark runs: builds the criterion bench binaries for an ARM board, copies
# them with the models and maps they read to the board over ssh/scp, runs every bench with
# `--bench` there and brings criterion's reports and the logs back.
#
#   bash benches/run_on_board.sh [options] USER@HOST [-- CRITERION_ARGS...]
#
# Options:
#   --target TRIPLE   Rust target of the board (default aarch64-unknown-linux-gnu); `host`
#                     builds for this machine instead (no --target, i.e. target/debug).
#   --dir PATH        Folder on the board (default hfloc-bench, relative to the remote home).
#   --only a,b,...    Only these benches (default: all of benches/Cargo.toml's [[bench]]s).
#   --no-strip        Copy the binaries with their line tables (about 200 MB each instead
#                     of about 25 MB).
#   --out PATH        Where the results go here (default target/board/HOST-DATE).
#   --dry-run         Stage everything locally under --out and print the ssh/scp commands
#                     instead of running them.
#
# CRITERION_ARGS go to every bench binary (e.g. `-- --sample-size 20`). HFLOC_BENCH_LARGE=1
# in this environment is passed on to the board. SSH_OPTS (e.g. "-p 2222 -i key") is added
# to every ssh and scp call. The board needs nothing installed: the binaries are static
# apart from glibc.
#
# Building for aarch64 once: `rustup target add aarch64-unknown-linux-gnu` and
# `apt-get install gcc-aarch64-linux-gnu` (the linker is set in .cargo/config.toml); the
# first build compiles tract for the target (about 15 minutes on two cores).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

target=aarch64-unknown-linux-gnu
remote_dir=hfloc-bench
only=""
strip=1
out=""
dry_run=0
host=""
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --target) target=$2; shift 2 ;;
    --dir) remote_dir=$2; shift 2 ;;
    --only) only=$2; shift 2 ;;
    --no-strip) strip=0; shift ;;
    --out) out=$2; shift 2 ;;
    --dry-run) dry_run=1; shift ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,26p' "$0"; exit 0 ;;
    -*) echo "run_on_board.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *)
      if [ -n "$host" ]; then echo "run_on_board.sh: one host only, got $host and $1" >&2; exit 2; fi
      host=$1; shift ;;
  esac
done
if [ -z "$host" ]; then
  echo "usage: bash benches/run_on_board.sh [options] USER@HOST [-- CRITERION_ARGS...] (see --help)" >&2
  exit 2
fi
out=${out:-target/board/${host//[^A-Za-z0-9._-]/_}-$(date +%Y%m%d-%H%M%S)}
read -r -a ssh_opts <<<"${SSH_OPTS:-}"

target_args=()
strip_tool=strip
if [ "$target" != host ]; then
  target_args=(--target "$target")
  strip_tool=${target%%-*}-linux-gnu-strip
fi

# 1. The bench executables, as cargo reports them (one compiler-artifact line per target).
# Building with --workspace keeps features unified with every other build of the tree;
# `--bench '*'` (not `--benches`, which also builds every library as a bench, hfmap's
# plotting stack with its C++ and fontconfig build scripts included) builds only what the
# benches link.
cargo_cmd=(cargo test --workspace --bench '*' --no-run "${target_args[@]}" --message-format=json)
echo "building and listing bench binaries: ${cargo_cmd[*]}" >&2
list=$("${cargo_cmd[@]}" 2>/dev/null | python3 -c '
import json, sys
only = set(filter(None, sys.argv[1].split(",")))
for line in sys.stdin:
    try:
        msg = json.loads(line)
    except ValueError:
        continue
    if msg.get("reason") != "compiler-artifact" or not msg.get("executable"):
        continue
    t = msg["target"]
    if "bench" in t["kind"] and "hfloc-benches" in msg["package_id"] and (not only or t["name"] in only):
        print(t["name"], msg["executable"])
' "$only")
if [ -z "$list" ]; then
  echo "run_on_board.sh: cargo reported no bench binaries for ${target} (did the build fail? run: ${cargo_cmd[*]%--message-format=json})" >&2
  exit 1
fi

# 2. Stage binaries, models and the data the benches read, in the layout HFLOC_ROOT expects.
stage="$out/stage"
rm -rf "$stage"
mkdir -p "$stage/bin"
names=()
while read -r name exe; do
  names+=("$name")
  if [ "$strip" = 1 ] && command -v "$strip_tool" >/dev/null; then
    "$strip_tool" -o "$stage/bin/$name" "$exe"
  else
    [ "$strip" = 1 ] && echo "($strip_tool not found: copying $name unstripped)" >&2
    cp "$exe" "$stage/bin/$name"
  fi
done <<<"$list"
for dir in models build/models/test build/models/test-480x640 build/models/teachers maps/fountain-P11 build/maps; do
  if [ -d "$dir" ]; then
    mkdir -p "$stage/$(dirname "$dir")"
    # Model and map files only: no caches, no sources.
    rsync -a --include='*/' --include='*.onnx' --include='*.json' --include='*.hfmap' \
      --include='*.txt' --include='*.jpg' --include='*.png' --include='*.md' --exclude='*' \
      "$dir/" "$stage/$dir/" 2>/dev/null || cp -r "$dir" "$stage/$(dirname "$dir")/"
  fi
done
# Real maps are localized with a query of their own scene: stage each scene's COLMAP text
# files and query images under maps/<scene> (where the frame bench looks first).
for map in build/maps/*.hfmap; do
  [ -e "$map" ] || continue
  scene=$(basename "$map" .hfmap)
  for dir in maps/"$scene" ../shared/datasets/*/"$scene"; do
    if [ -f "$dir/queries.txt" ] && [ ! -d "$stage/maps/$scene" ]; then
      mkdir -p "$stage/maps/$scene/images"
      cp "$dir"/*.txt "$stage/maps/$scene/"
      while read -r query; do
        [ -n "$query" ] && cp "$dir/images/$query" "$stage/maps/$scene/images/"
      done < "$dir/queries.txt"
    fi
  done
done
echo "staged $(du -sh "$stage" | cut -f1) in $stage: ${names[*]}" >&2

# 3. The script that runs on the board.
large=${HFLOC_BENCH_LARGE:-0}
{
  echo 'set -u'
  echo "cd \"\$HOME/$remote_dir\" 2>/dev/null || cd \"$remote_dir\""
  echo 'export HFLOC_ROOT=$PWD CRITERION_HOME=$PWD/criterion'
  echo "export HFLOC_BENCH_LARGE=$large"
  echo 'mkdir -p logs criterion'
  echo '{ uname -a; cat /proc/cpuinfo; nproc; free -m; } > logs/machine.txt 2>&1'
  for name in "${names[@]}"; do
    printf 'echo "== %s" >&2; ./bin/%s --bench' "$name" "$name"
    if [ ${#extra[@]} -gt 0 ]; then printf ' %q' "${extra[@]}"; fi
    printf ' > logs/%s.log 2>&1 || echo "%s failed, see logs/%s.log" >&2\n' "$name" "$name" "$name"
  done
} > "$stage/run.sh"

# 4. Copy, run, collect.
ssh_cmd=(ssh "${ssh_opts[@]}" "$host")
opts=${SSH_OPTS:+$SSH_OPTS }
commands=(
  "ssh ${opts}$host mkdir -p $remote_dir"
  "scp ${opts}-r $stage/. $host:$remote_dir/"
  "ssh ${opts}$host bash $remote_dir/run.sh"
  "scp ${opts}-r $host:$remote_dir/criterion $host:$remote_dir/logs $out/"
)
if [ "$dry_run" = 1 ]; then
  printf 'dry run; would run:\n'
  printf '  %s\n' "${commands[@]}"
  exit 0
fi
"${ssh_cmd[@]}" mkdir -p "$remote_dir"
scp "${ssh_opts[@]}" -r "$stage/." "$host:$remote_dir/"
"${ssh_cmd[@]}" bash "$remote_dir/run.sh"
scp "${ssh_opts[@]}" -r "$host:$remote_dir/criterion" "$host:$remote_dir/logs" "$out/"
echo "results in $out (criterion reports under $out/criterion, logs under $out/logs)" >&2
if command -v python3 >/dev/null; then
  python3 benches/peers/summary.py "$out/criterion" || true
fi
