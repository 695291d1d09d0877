#!/usr/bin/env bash
# The compose cluster tried as a new user tries it, every command printed with its output (the
# token and the database password masked): needs a Docker engine with docker-compose and the
# image built (`docker build --network host -t ciql:0.1.0 --target runtime .`), and
# target/release/ciql on the host. Not part of `make test`. It
#   1. starts postgres, the api and two workers and waits until all four are healthy;
#   2. uploads the human Better(30) demonstrations and trains two jobs, one per worker;
#   3. SIGKILLs the worker running job 1 at its update 3000, waits for the lease to expire,
#      starts the worker again and waits until both jobs end (job 1 resumes from its last
#      checkpoint, saved every 1000 updates);
#   4. SIGSTOPs the other worker until Docker reports it unhealthy, then SIGCONTs it;
#   5. runs `down` and `up` and lists the jobs and datasets again (the volumes keep them),
#      then removes the trial's containers and volumes (project `ciql-trial`).
# Usage: scripts/compose_trial.sh [DEMOS.hdf5]
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
demos=${1:-../shared/data/robosuite-lift-iiwa-human/better_30.obs.hdf5}
CIQL_TOKEN=$(openssl rand -hex 16)
CIQL_PG_PASSWORD=$(openssl rand -hex 16)
export CIQL_TOKEN CIQL_PG_PASSWORD
ciql() { target/release/ciql --addr http://127.0.0.1:50052 --token "$CIQL_TOKEN" "$@"; }
mask() { sed "s/$CIQL_TOKEN/\$CIQL_TOKEN/g;s/$CIQL_PG_PASSWORD/\$CIQL_PG_PASSWORD/g"; }
run() { echo "\$ $*" | mask; "$@" 2>&1 | mask; echo; }
# A compose project of its own (its own containers and volumes), removed with its volumes
# before and after: the trial starts from nothing, as a new user does.
compose() { docker-compose --project-name ciql-trial --profile cluster "$@"; }
cid() { compose ps -q "$1"; }
health() { docker inspect -f '{{.State.Health.Status}}' "$(cid "$1")" 2>/dev/null; }
# Wait up to $2 s until service $1's health is $3.
wait_health() {
  local t0=$SECONDS
  while [ $((SECONDS - t0)) -lt "$2" ]; do
    [ "$(health "$1")" = "$3" ] && { echo "# $1 $3 after $((SECONDS - t0)) s"; return 0; }
    sleep 2
  done
  echo "# $1 not $3 after $2 s (it is $(health "$1"))"; return 1
}
compose down -v >/dev/null 2>&1
job() { ciql --json job "$1" | python3 -c "import json,sys; print(json.load(sys.stdin).get('$2', ''))" 2>/dev/null; }

run compose up -d postgres api worker-1 worker-2
for s in postgres api worker-1 worker-2; do wait_health $s 180 healthy; done
run compose ps
run ciql upload "$demos" --name better
run ciql train --dataset 1 --algorithm ciql-a --updates 6000 --seeds 0,1 --checkpoint-every 1000 \
  --test-episodes 100 --name cluster
sleep 20
run ciql jobs

# The worker running job 1, killed at its update 3000.
for _ in $(seq 300); do
  step=$(job 1 step); [ "${step:-0}" -ge 3000 ] && break; sleep 2
done
w=$(job 1 worker)
echo "# job 1 at update $step on $w"
run compose kill "$w"
t0=$SECONDS
until [ "$(job 1 state)" = queued ] || [ $((SECONDS - t0)) -gt 120 ]; do sleep 1; done
echo "# job 1 queued again $((SECONDS - t0)) s after the kill (its lease expired)"
run ciql jobs
run compose start "$w"
wait_health "$w" 120 healthy
for _ in $(seq 360); do
  [ "$(ciql jobs | grep -c -E 'succeeded|failed')" -ge 2 ] && break; sleep 5
done
run ciql jobs
run ciql job 1
echo '$ ciql watch 1 | grep attempt'; ciql watch 1 2>&1 | grep attempt | mask; echo
run compose ps

# A worker that stops heart-beating is reported unhealthy, and healthy again once it goes on.
other=worker-2; [ "$w" = worker-2 ] && other=worker-1
pid=$(docker inspect -f '{{.State.Pid}}' "$(cid $other)")
run kill -STOP "$pid"
wait_health $other 180 unhealthy
run docker inspect -f '{{json .State.Health.Log}}' "$(cid $other)"
run compose ps
run kill -CONT "$pid"
wait_health $other 120 healthy

# down / up keeps the data (the named volumes).
run compose down
run compose up -d postgres api worker-1 worker-2
for s in postgres api worker-1 worker-2; do wait_health $s 180 healthy; done
run compose ps
run ciql jobs
run ciql datasets list
run compose down -v
