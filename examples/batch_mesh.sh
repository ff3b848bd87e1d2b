#!/usr/bin/env bash
# Mesh every point cloud of a folder (.ply, .las, .laz) with hybrid-mesh and print a summary table.
#
#   examples/batch_mesh.sh IN_DIR OUT_DIR [hybrid-mesh options...]
#
# IN_DIR/NAME.ply (or NAME.las, NAME.laz) becomes OUT_DIR/NAME.ply, and its run report
# OUT_DIR/NAME.stats.json (hybrid-mesh --stats-json). Options after OUT_DIR go to every
# run (e.g. --max-hole 0, --memory-limit 2GB, or --classes ground for a folder of LAZ
# tiles: a ground surface per tile). A file that fails does not stop the batch: its error line goes
# to stderr and its row says why. The summary (file, points, triangles, seconds, peak
# memory, status) goes to stdout.
#
# Exit status: 0 when every file was meshed; 1 when any failed or went over
# --memory-limit; 2 for a usage error; 130/143 when interrupted (the batch stops).
#
# Environment: HYBRID_MESH, the command (default "hybrid-mesh"; e.g.
# "python3 -m hybrid_mesher"); PYTHON, the interpreter that reads the JSON reports
# (default python3).
set -uo pipefail

usage() {
    echo "usage: $(basename "$0") IN_DIR OUT_DIR [hybrid-mesh options...]" >&2
    exit 2
}

[[ $# -ge 2 ]] || usage
in_dir=$1
out_dir=$2
shift 2
[[ -d $in_dir ]] || { echo "error: $in_dir: not a folder" >&2; exit 2; }
mkdir -p -- "$out_dir" || exit 1
if [[ $(cd -- "$in_dir" && pwd -P) == $(cd -- "$out_dir" && pwd -P) ]]; then
    echo "error: $out_dir: the output folder must differ from the input folder" >&2
    exit 2
fi
read -r -a mesh_cmd <<< "${HYBRID_MESH:-hybrid-mesh}"
python=${PYTHON:-python3}

shopt -s nullglob
shopt -s nocaseglob
inputs=("$in_dir"/*.ply "$in_dir"/*.las "$in_dir"/*.laz)
shopt -u nocaseglob
if [[ ${#inputs[@]} -eq 0 ]]; then
    echo "error: $in_dir: no .ply, .las or .laz files" >&2
    exit 1
fi
# one sorted list whatever the suffix (tiles named by position then come in order)
mapfile -d '' -t inputs < <(printf '%s\0' "${inputs[@]}" | LC_ALL=C sort -z)

errlog=$(mktemp "${TMPDIR:-/tmp}/batch_mesh.XXXXXX") || exit 1
trap 'rm -f -- "$errlog"' EXIT

# points, triangles, seconds and peak MiB from one JSON report, space-separated
read_report() {
    "$python" -c 'import json, sys; d = json.load(open(sys.argv[1]))
print(d["points"], d["triangles"], "%.2f" % d["wall_time_s"], "%.1f" % d["peak_memory_mb"])' "$1"
}

rows=()
n_ok=0
n_failed=0
stopped=0
for input in "${inputs[@]}"; do
    name=$(basename -- "$input")
    stem=${name%.*}
    report="$out_dir/$stem.stats.json"
    rm -f -- "$report"  # a report left from an earlier batch must not pass for this run's
    "${mesh_cmd[@]}" "$input" -o "$out_dir/$stem.ply" --stats-json "$report" "$@" 2>"$errlog"
    code=$?
    case $code in
        0) status=ok ;;
        3) status="over memory limit" ;;
        130 | 143) status=interrupted ;;
        *) status="failed ($code)" ;;
    esac
    if [[ $code -ne 0 ]]; then
        # the command's own one-line message (warnings and the report stay in the log)
        grep '^Error: ' "$errlog" | tail -n 1 >&2
    fi
    numbers="- - - -"
    if [[ -f $report ]]; then
        numbers=$(read_report "$report") || numbers="- - - -"
    fi
    read -r points triangles seconds peak <<< "$numbers"
    rows+=("$name"$'\t'"$points"$'\t'"$triangles"$'\t'"$seconds"$'\t'"$peak"$'\t'"$status")
    if [[ $code -eq 0 ]]; then
        n_ok=$((n_ok + 1))
    else
        n_failed=$((n_failed + 1))
    fi
    if [[ $code -eq 130 || $code -eq 143 ]]; then
        stopped=$code
        break
    fi
done

printf '%-28s %12s %12s %9s %9s  %s\n' file points triangles seconds "peak MiB" status
for row in "${rows[@]}"; do
    IFS=$'\t' read -r name points triangles seconds peak status <<< "$row"
    printf '%-28s %12s %12s %9s %9s  %s\n' "$name" "$points" "$triangles" "$seconds" "$peak" "$status"
done
echo "${#rows[@]} files: $n_ok meshed, $n_failed failed"

if [[ $stopped -ne 0 ]]; then
    exit "$stopped"
fi
[[ $n_failed -eq 0 ]]
