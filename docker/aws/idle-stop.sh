#!/usr/bin/env bash
# The head's idle stop, run every minute by cron on the head's host (/etc/cron.d/tmcl-idle-stop, which
# the head's first boot writes: docker/cluster.yaml, UserData). It asks Ray, inside Ray's container
# `tmcl`, whether the cluster has had no job running and no worker up for TMCL_IDLE_STOP_MINUTES minutes
# (the cluster file's docker.run_options set 60): `python -m workers.infra.idle_stop` (exit 0: stop now). Then
# `shutdown -h now`, which the head's InstanceInitiatedShutdownBehavior (terminate) turns into its
# termination: nothing of the cluster bills any more, the runs stay in RDS and the bucket.
# Off: TMCL_IDLE_STOP_MINUTES=0 in the cluster file (before `ray up`), or on a running head
#   ray exec docker/cluster.yaml --run-env host 'sudo touch /opt/tmcl/keep-up'     (rm it to turn it on)
# A head whose Ray container has not answered for 120 minutes in a row (a failed `ray up`, a container
# that died) is stopped too: NO_RAY_LIMIT below.
set -uo pipefail
KEEP_UP=/opt/tmcl/keep-up
NO_RAY=/opt/tmcl/no-ray-since
NO_RAY_LIMIT=$((120 * 60))
stamp() { date '+%Y-%m-%d %H:%M:%S'; }

if [ -e "$KEEP_UP" ]; then
    exit 0
fi
out=$(timeout 120 docker exec tmcl python -m workers.infra.idle_stop --state /tmp/tmcl-idle-since 2>&1)
rc=$?
if [ "$rc" -eq 0 ]; then
    echo "$(stamp) $out"
    shutdown -h now
    exit 0
fi
if [ "$rc" -eq 1 ]; then  # in use, idle for less than the limit, or off: Ray answered
    rm -f "$NO_RAY"
    exit 0
fi
# Ray did not answer (2), or there is no container (docker's own exit codes)
now=$(date +%s)
[ -s "$NO_RAY" ] || echo "$now" > "$NO_RAY"
since=$(cat "$NO_RAY")
if [ $((now - since)) -ge "$NO_RAY_LIMIT" ]; then
    echo "$(stamp) no answer from Ray's container for $(((now - since) / 60)) min (last: ${out:0:200}): stopping the head"
    shutdown -h now
fi
