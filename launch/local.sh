#!/usr/bin/env bash
# Start N processes of one multi-host run on this machine (a local coordinator, CPU collectives).
#   launch/local.sh N COMMAND...   e.g. launch/local.sh 2 python -m str2_jax.train --config configs/tiny.py
# Each process gets STR2_COORDINATOR, STR2_NUM_PROCESSES and STR2_PROCESS_ID (read by
# str2_jax.parallel.initialize); logs go to ${STR2_LOG_DIR:-.}/process-I.log. Exits non-zero if any fails.
set -euo pipefail
n=${1:?usage: launch/local.sh N COMMAND...}; shift
port=${STR2_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
logs=${STR2_LOG_DIR:-.}
mkdir -p "$logs"
pids=()
for ((i = 0; i < n; i++)); do
  STR2_COORDINATOR="127.0.0.1:$port" STR2_NUM_PROCESSES="$n" STR2_PROCESS_ID="$i" "$@" >"$logs/process-$i.log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
exit $status
