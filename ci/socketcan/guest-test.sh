#!/usr/bin/env bash
# The SocketCAN session inside the check's VM, chrooted into the host's root (read-only; /tmp is a tmpfs).
#
#   guest-test.sh RESULTS      RESULTS: the writable results share (holds guest.env from run.sh)
#
# Runs candump, the emulated drive and the tuner on vcan0 (created by the guest's init), stops candump and
# the drive with SIGINT and writes each exit code to RESULTS/<name>.rc. The verdict is run.sh's, on the host.
set -u
R=${1:?usage: guest-test.sh RESULTS}
# shellcheck source=/dev/null
. "$R/guest.env"
: "${SC_PROJECT:?}" "${SC_PACING:=0.05}" "${SC_TUNE_TIMEOUT:=490}" "${SC_EMULATOR_START_TIMEOUT:=180}"

export HOME=/tmp/home XDG_CACHE_HOME=/tmp/cache MPLCONFIGDIR=/tmp/matplotlib NUMBA_CACHE_DIR=/tmp/numba-cache
export MPLBACKEND=Agg PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 COLUMNS=120
mkdir -p "$HOME" "$XDG_CACHE_HOME" "$MPLCONFIGDIR" "$NUMBA_CACHE_DIR"
# run.sh compiled the drive's loop for numba's generic target on the host (3 min under TCG otherwise);
# numba needs a writable cache folder, so the read-only copy goes to the tmpfs.
if [ -n "${SC_NUMBA_CACHE:-}" ] && [ -d "$SC_NUMBA_CACHE" ]; then
    cp -a "$SC_NUMBA_CACHE/." "$NUMBA_CACHE_DIR/"
    export NUMBA_CPU_NAME=generic
fi
if [ -n "${SC_MPL_CACHE:-}" ] && [ -d "$SC_MPL_CACHE" ]; then
    cp -a "$SC_MPL_CACHE/." "$MPLCONFIGDIR/"
fi

uptime_s() { cut -d' ' -f1 /proc/uptime; }
log() { echo "guest-test: [$(uptime_s) s] $*" | tee -a "$R/guest.log"; }
since() { awk -v a="$1" -v b="$(uptime_s)" 'BEGIN { printf "%.1f", b - a }'; }

# Job control: background jobs keep SIGINT at its default (a non-interactive shell would ignore it, and
# Python would then never raise KeyboardInterrupt), so `kill -INT` stops them like Ctrl-C.
set -m

# Stop job $1 (pid) named $2 with SIGINT; SIGKILL after $3 s. Writes RESULTS/$2.rc.
stop_job() {
    local pid=$1 name=$2 grace=$3 t=0
    if kill -0 "$pid" 2>/dev/null; then
        kill -INT "$pid"
        while kill -0 "$pid" 2>/dev/null && [ "$t" -lt $((grace * 10)) ]; do sleep 0.1; t=$((t + 1)); done
        if kill -0 "$pid" 2>/dev/null; then
            log "$name did not stop within ${grace} s of SIGINT: SIGKILL"
            kill -KILL "$pid"
        fi
    else
        log "$name had already exited before SIGINT"
    fi
    wait "$pid"
    local rc=$?
    echo "$rc" > "$R/$name.rc"
    log "$name exit code $rc"
}

cd "$SC_PROJECT" || { log "no project at $SC_PROJECT"; exit 91; }
log "project $SC_PROJECT, pacing $SC_PACING, python $(.venv/bin/python -c 'import sys; print(sys.version.split()[0])')"
ip -s -d link show dev vcan0 > "$R/vcan0-before.txt" 2>&1

t0=$(uptime_s)
candump -L -d vcan0 > "$R/session.log" 2> "$R/candump.err" &
candump_pid=$!

.venv/bin/drive-emulator run --interface socketcan --channel vcan0 --pacing "$SC_PACING" \
    --param-file "$R/params.json" > "$R/emulator.out" 2> "$R/emulator.err" &
emulator_pid=$!

# The drive is on the bus once it says so (its compiled loop is ready before it boots the node).
waited=0
until grep -q "Ctrl-C stops" "$R/emulator.err" 2>/dev/null; do
    if ! kill -0 "$emulator_pid" 2>/dev/null; then
        log "the emulator exited before it was on the bus"
        break
    fi
    if [ "$waited" -ge $((SC_EMULATOR_START_TIMEOUT * 2)) ]; then
        log "the emulator is not on the bus after ${SC_EMULATOR_START_TIMEOUT} s"
        break
    fi
    sleep 0.5
    waited=$((waited + 1))
done
log "emulator up after $(since "$t0") s"
echo "$(since "$t0")" > "$R/emulator-start.s"

t1=$(uptime_s)
timeout -s INT -k 15 "$SC_TUNE_TIMEOUT" .venv/bin/servo-tune tune --interface socketcan --channel vcan0 \
    --report "$R/report" --json > "$R/report.json" 2> "$R/tuner.err"
tuner_rc=$?
echo "$tuner_rc" > "$R/tuner.rc"
echo "$(since "$t1")" > "$R/tuner.s"
log "tuner exit code $tuner_rc after $(since "$t1") s$([ "$tuner_rc" = 124 ] && echo " (timeout ${SC_TUNE_TIMEOUT} s)")"

stop_job "$emulator_pid" emulator 30
sleep 0.5  # the drive's last frames reach candump
stop_job "$candump_pid" candump 10
ip -s -d link show dev vcan0 > "$R/vcan0-after.txt" 2>&1
log "session done after $(since "$t0") s"
exit 0
