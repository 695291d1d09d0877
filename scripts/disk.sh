# Sourced by scripts/deps.sh and scripts/deps_python.sh: stop early, with the figures, when
# the disk holding a folder cannot take what is about to be written there, rather than fail
# half-way through a download with pip's "[Errno 28] No space left on device".
#   need_free_mib FOLDER MIB WHAT
need_free_mib() {
  local folder=$1 need=$2 what=$3 avail
  avail=$(df -Pm "$folder" 2>/dev/null | awk 'NR == 2 {print $4}')
  if [ -n "$avail" ] && [ "$avail" -lt "$need" ]; then
    echo "deps: $what needs about $need MiB free on the disk holding $folder; it has $avail MiB (df -m $folder)" >&2
    return 1
  fi
}
