#!/usr/bin/env bash
# make test-socketcan: the drive emulator and the tuner on a real SocketCAN bus (vcan0), in a QEMU VM.
#
# The host kernel need not have CAN: a Debian 6.1 kernel (newest linux-image-6.1.0-*-amd64 apt knows)
# boots under QEMU's TCG with a busybox initramfs (.ci/socketcan/init), creates vcan0 and chroots into
# this machine's root, shared read-only over 9p, where .ci/socketcan/guest-test.sh runs candump, the
# emulated drive (scaled pacing) and `servo-tune tune`, with a CPU hog per guest core for the whole
# tuning. Results come back through a second, writable 9p share: the run folder out/socketcan/<timestamp>/
# (serial console, candump log, stderr of each process, the tuning report, the drive's counters). This
# script then checks them, including that no stream sample was lost at the source; the exit status is the
# verdict (0 pass, 1 fail).
#
# Environment (all optional):
#   SOCKETCAN_PACING        emulator pacing factor in the guest (default 0.05)
#   SOCKETCAN_TUNE_TIMEOUT  wall-clock limit of `servo-tune tune` in the guest, s (default 900)
#   SOCKETCAN_VM_TIMEOUT    wall-clock limit of the whole VM, s (default 1000)
#   SOCKETCAN_CACHE         kernel, numba and matplotlib cache (default $XDG_CACHE_HOME or ~/.cache,
#                           then servo-commissioning/socketcan), keyed by kernel package and version
#   SOCKETCAN_OUT           run folder (default <project>/out/socketcan/<timestamp>)
#   SOCKETCAN_KERNEL_PKG    a specific linux-image-6.1.0-N-amd64 instead of the newest
#   SOCKETCAN_CPU           QEMU -cpu model (default max)
#   SOCKETCAN_APPEND        extra guest kernel arguments
#   SOCKETCAN_GUEST_SCRIPT  run this (an absolute path on the host) in the guest instead of guest-test.sh
#   SOCKETCAN_CPU_HOGS      busy-loop processes in the guest during the tuning (default: one per guest core)
#   SOCKETCAN_MASTER_S      drive time of the CSP master run after the tuning, s (default 0.3)
#   SOCKETCAN_MASTER_PACING the emulator's pacing factor in that run (default 0.0025)
# Needs root for apt-get (only when a tool or the kernel is missing) and no network but the package
# registry: the VM has no network device at all.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
PACING=${SOCKETCAN_PACING:-0.05}
TUNE_TIMEOUT=${SOCKETCAN_TUNE_TIMEOUT:-900}
VM_TIMEOUT=${SOCKETCAN_VM_TIMEOUT:-1000}
# outside the work tree: nothing here can end up in a commit (kernel ~9 MB, numba and matplotlib caches)
CACHE=${SOCKETCAN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/servo-commissioning/socketcan}
OUT=${SOCKETCAN_OUT:-$ROOT/out/socketcan/$(date +%Y%m%d-%H%M%S)}
PY=$ROOT/.venv/bin/python
# the project's own code first, also in a worktree whose venv was installed from another checkout
export PYTHONPATH=$ROOT
NUMBA_CACHE=$CACHE/numba-generic
MPL_CACHE=$CACHE/matplotlib
# insmod order (each after what it depends on). can-bcm: python-can's send_periodic (canopen's heartbeat
# producer) opens a CAN_BCM socket, EPROTONOSUPPORT without it. can-dev is not needed by vcan.
MODULES="virtio_ring virtio virtio_pci_modern_dev virtio_pci_legacy_dev virtio_pci netfs fscache 9pnet
9pnet_virtio 9p can can-raw can-bcm can-dev vcan"
STREAM_ID=281 # TPDO2 of node 1 (0x280 + 1), the velocity stream

say() { echo "socketcan: $*" >&2; }
die() {
    say "error: $*"
    [ -d "$OUT" ] && say "logs: $OUT"
    exit 1
}

# ---------------------------------------------------------------------------------------- host tools
apt_install() {
    say "installing $*"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq "$@" > "$OUT/apt.log" 2>&1 \
        || { apt-get update -qq >> "$OUT/apt.log" 2>&1 && apt-get install -y -qq "$@" >> "$OUT/apt.log" 2>&1; } \
        || die "apt-get install $* failed (see $OUT/apt.log)"
}

installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "ok installed"; }

ensure_tools() {
    local missing=()
    command -v qemu-system-x86_64 > /dev/null || missing+=(qemu-system-x86)
    installed busybox-static || missing+=(busybox-static)
    command -v candump > /dev/null || missing+=(can-utils)
    command -v cpio > /dev/null || missing+=(cpio)
    command -v gzip > /dev/null || missing+=(gzip)
    if [ ${#missing[@]} -gt 0 ]; then apt_install "${missing[@]}"; fi
    [ -x "$PY" ] || die "no $PY: build the venv first (make test-socketcan depends on it)"
}

# --------------------------------------------------------------------------- kernel and its modules
newest_kernel_package() {
    apt-cache search --names-only '^linux-image-6\.1\.0-[0-9]+-amd64$' 2> /dev/null | awk '{print $1}' \
        | sort -V | tail -n 1
}

modules_cached() {
    local m
    for m in $MODULES; do [ -f "$KDIR/modules/$m.ko" ] || return 1; done
}

# Sets KDIR: $CACHE/<package>_<version>, holding vmlinuz, modules/<name>.ko and release.
ensure_kernel() {
    local pkg=${SOCKETCAN_KERNEL_PKG:-} version=""
    [ -n "$pkg" ] || pkg=$(newest_kernel_package)
    if [ -z "$pkg" ]; then
        apt-get update -qq > "$OUT/apt-update.log" 2>&1 || true
        pkg=$(newest_kernel_package)
    fi
    if [ -n "$pkg" ]; then
        version=$(apt-cache show --no-all-versions "$pkg" 2> /dev/null | awk '/^Version:/ {print $2; exit}')
    fi
    if [ -z "$pkg" ] || [ -z "$version" ]; then
        # no package lists (offline): the newest complete cache entry
        KDIR=$(ls -d "$CACHE"/linux-image-6.1.0-*-amd64_* 2> /dev/null | sort -V | while read -r KDIR; do
            [ -f "$KDIR/.complete" ] && modules_cached && echo "$KDIR"
        done | tail -n 1)
        [ -n "$KDIR" ] || die "apt-cache knows no linux-image-6.1.0-*-amd64 and nothing is cached in $CACHE"
        say "apt-cache has no 6.1 kernel; using the cached $(basename "$KDIR")"
        return
    fi
    KDIR=$CACHE/${pkg}_$version
    if [ -f "$KDIR/.complete" ] && modules_cached; then
        say "kernel $pkg $version (cached in $KDIR)"
        return
    fi
    say "kernel $pkg $version: downloading into $KDIR"
    local work
    work=$(mktemp -d "$CACHE/.download.XXXXXX")
    (cd "$work" && apt-get download -o APT::Sandbox::User=root "$pkg=$version") > "$OUT/apt-download.log" 2>&1 \
        || { rm -rf "$work"; die "apt-get download $pkg=$version failed (see $OUT/apt-download.log)"; }
    dpkg -x "$work"/*.deb "$work/x"
    local release
    release=$(ls "$work/x/lib/modules")
    rm -rf "$KDIR"
    mkdir -p "$KDIR/modules"
    cp "$work/x/boot/vmlinuz-$release" "$KDIR/vmlinuz"
    echo "$release" > "$KDIR/release"
    local m f
    for m in $MODULES; do
        f=$(find "$work/x/lib/modules/$release" \( -name "$m.ko" -o -name "$m.ko.xz" -o -name "$m.ko.zst" \
            -o -name "$m.ko.gz" \) | head -n 1)
        [ -n "$f" ] || { rm -rf "$work"; die "$pkg has no module $m"; }
        case $f in # busybox insmod takes plain .ko files
            *.ko) cp "$f" "$KDIR/modules/$m.ko" ;;
            *.xz) xz -dc "$f" > "$KDIR/modules/$m.ko" ;;
            *.zst) zstd -dcq "$f" > "$KDIR/modules/$m.ko" ;;
            *.gz) gzip -dc "$f" > "$KDIR/modules/$m.ko" ;;
        esac
    done
    rm -rf "$work"
    touch "$KDIR/.complete"
}

# ------------------------------------------------------------------------------------------ initramfs
build_initramfs() {
    local tree
    tree=$(mktemp -d)
    mkdir -p "$tree/bin" "$tree/lib/modules" "$tree/dev" "$tree/proc" "$tree/sys" "$tree/host"
    cp /bin/busybox "$tree/bin/busybox"
    cp "$HERE/init" "$tree/init"
    chmod 755 "$tree/init" "$tree/bin/busybox"
    cp "$KDIR"/modules/*.ko "$tree/lib/modules/"
    for m in $MODULES; do echo "$m"; done > "$tree/modules.list"
    (cd "$tree" && find . -print0 | cpio --null -o -H newc --quiet) | gzip -1 > "$OUT/initramfs.cpio.gz"
    rm -rf "$tree"
}

# --------------------------------------------------------------------------------- numba's cache
# The drive's compiled loop takes ~7 s to compile on this host and ~3 min under TCG, so it is compiled
# here, for numba's generic x86-64 target (the host's and the guest's CPU features differ, a generic
# build loads on both), by starting the emulator briefly on python-can's virtual bus. The guest copies
# this cache to its tmpfs and runs with the same NUMBA_CPU_NAME. numba recompiles when a source changes.
prewarm_numba() {
    mkdir -p "$NUMBA_CACHE"
    local log=$OUT/prewarm-emulator.err t=0 pid
    set -m # the background job keeps SIGINT (Python's KeyboardInterrupt) at its default
    NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=$NUMBA_CACHE MPLBACKEND=Agg "$ROOT/.venv/bin/drive-emulator" run \
        --interface virtual --channel "socketcan-prewarm-$$" --pacing "$PACING" \
        --param-file "$OUT/prewarm-params.json" > /dev/null 2> "$log" &
    pid=$!
    set +m
    until grep -q "Ctrl-C stops" "$log"; do
        kill -0 "$pid" 2> /dev/null || break
        [ "$t" -lt 1500 ] || break
        sleep 0.2
        t=$((t + 1))
    done
    kill -INT "$pid" 2> /dev/null || true
    wait "$pid" || true
    grep -q "Ctrl-C stops" "$log" || die "the emulator did not start on the host's virtual bus (see $log)"
    # matplotlib's font list (the report's plots): built once here, not in every guest's tmpfs
    mkdir -p "$MPL_CACHE"
    MPLCONFIGDIR=$MPL_CACHE MPLBACKEND=Agg "$PY" -c "import matplotlib.font_manager" 2>> "$log" \
        || die "matplotlib's font cache (see $log)"
}

# ------------------------------------------------------------------------------------------- the run
mkdir -p "$OUT" "$CACHE"
OUT=$(cd "$OUT" && pwd)
ensure_tools
ensure_kernel
build_initramfs
t_prewarm=$(date +%s.%N)
prewarm_numba
say "numba and matplotlib caches ready in $(awk -v a="$t_prewarm" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }') s"
{
    printf 'SC_PROJECT=%q\n' "$ROOT"
    printf 'SC_PACING=%q\n' "$PACING"
    printf 'SC_TUNE_TIMEOUT=%q\n' "$TUNE_TIMEOUT"
    printf 'SC_NUMBA_CACHE=%q\n' "$NUMBA_CACHE"
    printf 'SC_MPL_CACHE=%q\n' "$MPL_CACHE"
    printf 'SC_GUEST_SCRIPT=%q\n' "${SOCKETCAN_GUEST_SCRIPT:-$HERE/guest-test.sh}"
    [ -z "${SOCKETCAN_CPU_HOGS:-}" ] || printf 'SC_CPU_HOGS=%q\n' "$SOCKETCAN_CPU_HOGS"
    [ -z "${SOCKETCAN_MASTER_S:-}" ] || printf 'SC_MASTER_S=%q\n' "$SOCKETCAN_MASTER_S"
    [ -z "${SOCKETCAN_MASTER_PACING:-}" ] || printf 'SC_MASTER_PACING=%q\n' "$SOCKETCAN_MASTER_PACING"
} > "$OUT/guest.env"

say "booting $(cat "$KDIR/release") under QEMU TCG (limit ${VM_TIMEOUT} s); run folder $OUT"
t_start=$(date +%s.%N)
set +e
timeout -k 10 "$VM_TIMEOUT" qemu-system-x86_64 \
    -accel tcg -cpu "${SOCKETCAN_CPU:-max}" -smp 2 -m 2048 \
    -nodefaults -no-user-config -nographic -no-reboot -monitor none -nic none \
    -serial "file:$OUT/console.log" \
    -kernel "$KDIR/vmlinuz" -initrd "$OUT/initramfs.cpio.gz" \
    -append "console=ttyS0 panic=-1 loglevel=4 rdinit=/init ${SOCKETCAN_APPEND:-}" \
    -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap \
    -virtfs "local,path=$OUT,mount_tag=results,security_model=none,multidevs=remap" \
    < /dev/null > "$OUT/qemu.out" 2> "$OUT/qemu.err"
qemu_rc=$?
set -e
t_end=$(date +%s.%N)
vm_s=$(awk -v a="$t_start" -v b="$t_end" 'BEGIN { printf "%.1f", b - a }')

# ----------------------------------------------------------------------------------------- the verdict
failures=()
fail() { failures+=("$*"); }
# every "FAIL reason" line of a summary printed by a python check is a failure
fail_on_lines() {
    local line
    while IFS= read -r line; do
        case $line in
            FAIL\ *) fail "${line#FAIL }" ;;
        esac
    done <<< "$1"
}
rc_of() { if [ -f "$OUT/$1.rc" ]; then tr -d ' \n' < "$OUT/$1.rc"; else echo "missing"; fi; }

[ "$qemu_rc" = 0 ] || fail "qemu exit code $qemu_rc$([ "$qemu_rc" = 124 ] && echo " (VM timeout ${VM_TIMEOUT} s)")"
for name in guest tuner emulator candump master; do
    rc=$(rc_of "$name")
    [ "$rc" = 0 ] || fail "$name exit code $rc"
done

report_summary=$("$PY" - "$OUT/report.json" << 'EOF' 2>&1
import json, sys
try:
    report = json.load(open(sys.argv[1]))
except (OSError, ValueError) as error:
    print(f"FAIL report.json unreadable: {error}")
    sys.exit()
outcome = report.get("outcome")
print(f"INFO outcome {outcome}")
if outcome != "tuned":
    print(f"FAIL outcome is {outcome!r}, not 'tuned'")
verified = report.get("verified") or {}
peaking = verified.get("peaking_db")
target = (report.get("target") or {}).get("peaking_db", 1.0)
if peaking is None:
    print("FAIL no verified peaking in report.json")
else:
    print(f"INFO verified peaking {peaking:.2f} dB (target {target:g} dB)")
    if abs(peaking - 1.0) > 0.5:
        print(f"FAIL verified peaking {peaking:.2f} dB is not within 0.5 dB of 1 dB")
for key in ("crossover_hz", "phase_margin_deg", "gain_margin_db", "bandwidth_hz"):
    if isinstance(verified.get(key), (int, float)):
        print(f"INFO verified {key} {verified[key]:.1f}")
timing = report.get("timing") or {}
if timing:
    print(f"INFO tuner drive time {timing.get('drive_time_s', 0):.1f} s, wall {timing.get('wall_s', 0):.1f} s")
for message in report.get("messages", []):
    print(f"INFO message: {message}")
EOF
)
fail_on_lines "$report_summary"

frames=0 stream=0 drops=0
if [ -f "$OUT/session.log" ]; then
    frames=$(grep -c ' vcan0 ' "$OUT/session.log" || true)
    stream=$(grep -c " vcan0 $STREAM_ID#" "$OUT/session.log" || true)
    drops=$(grep -c 'DROPCOUNT' "$OUT/session.log" || true)
fi
[ "$stream" -gt 0 ] || fail "no stream frames (id $STREAM_ID) in session.log"
[ "$drops" = 0 ] || fail "candump reported dropped frames: $(grep -m 3 DROPCOUNT "$OUT/session.log" | tr '\n' ';')"

# ----- no stream sample lost at the source, with every guest core busy --------------------------------
# candump saw every frame the drive sent (no DROPCOUNT, checked above): a counter gap inside one stream
# run (from an enable write of 0x2120 sub 1 to the next) is a sample the drive never sent. The drive's
# own count of lost frames (0x2120 sub 5) must be 0, and every capture of the tuner complete.
source_summary=$("$PY" - "$OUT" "$STREAM_ID" << 'EOF' 2>&1
import json, re, sys
from pathlib import Path

import numpy as np

out, stream_id = Path(sys.argv[1]), sys.argv[2].upper()
COUNTER_MODULO = 1 << 14  # the stream frame's tick counter (bits 0-13)
SDO_REQUEST = "601"  # node 1's SDO server receives here

# stream runs and counter gaps, from candump's log
runs = frames = gaps = gap_samples = largest = repeated = 0
decimation, previous = 1, None
try:
    lines = (out / "session.log").read_text().splitlines()
except OSError as error:
    print(f"FAIL session.log unreadable: {error}")
    lines = []
for line in lines:
    parts = line.split()
    if len(parts) < 3 or "#" not in parts[2]:
        continue
    can_id, _, payload = parts[2].partition("#")
    if payload.startswith("R"):
        continue
    data = bytes.fromhex(payload)
    # expedited SDO download to 0x2120: sub 1 = 1 starts a stream run, sub 2 sets the decimation
    if can_id == SDO_REQUEST and len(data) == 8 and data[0] & 0xE2 == 0x22 and data[1:3] == b"\x20\x21":
        if data[3] == 2:
            decimation = data[4]
        elif data[3] == 1 and data[4] == 1:
            runs += 1
            previous = None
    elif can_id == stream_id and len(data) == 8:
        frames += 1
        counter = int.from_bytes(data[:2], "little") % COUNTER_MODULO
        if previous is not None:
            advance = (counter - previous) % COUNTER_MODULO
            if advance == 0:
                repeated += 1
            elif advance != decimation:
                gaps += 1
                gap_samples += advance // decimation - 1
                largest = max(largest, advance)
        previous = counter
print(f"INFO stream runs {runs}, {frames} frames, {gaps} counter gaps ({gap_samples} samples missing, "
      f"largest gap {largest} ticks), {repeated} repeated counters")
if gaps or repeated:
    print(f"FAIL stream samples lost at the source: {gap_samples} samples in {gaps} counter gaps (largest "
          f"{largest} ticks), {repeated} repeated counters in candump's log")

# the drive's counters (guest-test.sh read them after the tuning)
counters = {}
try:
    for line in (out / "drive-counters.txt").read_text().splitlines():
        name, value = line.split()
        counters[name] = int(value)
except (OSError, ValueError) as error:
    print(f"FAIL drive counters unreadable: {error}")
if "frames_lost" in counters:
    waits = ""
    if "send_waits" in counters:
        waited_ms = counters.get("send_wait_ms", "?")
        waits = f", {counters['send_waits']} waits for the transmit queue, {waited_ms} ms (sub 7, sub 8)"
    print(f"INFO drive frames sent {counters.get('frames_sent', '?')}, lost {counters['frames_lost']} "
          f"(0x2120 sub 4, sub 5){waits}")
    if counters["frames_lost"]:
        print(f"FAIL the drive lost {counters['frames_lost']} stream frames (0x2120 sub 5)")
else:
    print("FAIL the drive's lost-frame counter (0x2120 sub 5) was not read")

# the tuner's captures: the report's measurement and every capture's ticks in samples.npz
try:
    report = json.loads((out / "report.json").read_text())
except (OSError, ValueError):
    report = {}
lost = (report.get("measurement") or {}).get("lost_samples")
if lost:
    print(f"FAIL the tuner's measurement lost {lost} samples")
for message in report.get("messages", []):
    if re.search(r"lost \d+ of \d+ samples", message):
        print(f"FAIL a capture was measured again: {message}")
try:
    samples = np.load(out / "report" / "samples.npz")
except (OSError, ValueError) as error:
    print(f"FAIL samples.npz unreadable: {error}")
else:
    captured = []
    for key in sorted(k for k in samples.files if k.endswith("_tick")):
        name, tick = key.removesuffix("_tick"), samples[key]
        missing = int(np.sum(np.diff(tick) - 1)) if tick.size else 0
        captured.append(f"{name} {tick.size} samples ({missing} missing)")
        if missing:
            print(f"FAIL capture {name} misses {missing} samples")
    print(f"INFO captures {', '.join(captured) or 'none'}")
EOF
)
fail_on_lines "$source_summary"
# the kernel's input backlog drops during the session (/proc/net/softnet_stat, 2nd column, hex, per CPU)
softnet_drops() {
    local processed dropped rest sum=0
    while read -r processed dropped rest; do sum=$((sum + 16#$dropped)); done < "$1"
    echo "$sum"
}
backlog_drops="?"
if [ -f "$OUT/softnet-before.txt" ] && [ -f "$OUT/softnet-after.txt" ]; then
    backlog_drops=$(($(softnet_drops "$OUT/softnet-after.txt") - $(softnet_drops "$OUT/softnet-before.txt")))
fi

# ----- replay of the session log on the host: the same result and FRF as the live session ----------
if [ -f "$OUT/session.log" ] && [ -s "$OUT/report.json" ]; then
    if "$ROOT/.venv/bin/servo-tune" replay "$OUT/session.log" --node-id 1 --json \
            > "$OUT/replay.json" 2> "$OUT/replay.err"; then
        replay_verdict=$("$ROOT/.venv/bin/python" - "$OUT/report.json" "$OUT/replay.json" <<'PY'
import json, math, sys
live, replayed = (json.load(open(p)) for p in sys.argv[1:3])
# The samples and FRF arrays must be identical bit for bit. The fit and the gains come from LAPACK-based
# least squares, whose last bits depend on the CPU's kernels (the guest's emulated CPU is not the
# host's): equal to 1e-9 relative. On one machine a replay gives the result bit for bit (tests).
def close(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(close(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return a == b
same = (live["measurement"]["L"] == replayed["measurement"]["L"]
        and live["plant_frf"]["G"] == replayed["plant_frf"]["G"]
        and close(live["result"], replayed["result"]))
print("same" if same else f"differs: live {live['result']} replay {replayed['result']}")
PY
)
        [ "$replay_verdict" = same ] || fail "the replay of session.log $replay_verdict"
    else
        fail "servo-tune replay exit code $? (see $OUT/replay.err)"
    fi
else
    fail "no session.log or report.json to replay"
fi

# ----- real time with a master: the CSP run of benchmarks.master on vcan0 ------------------------------
master_summary=$("$PY" - "$OUT/master.json" << 'EOF' 2>&1
import json, sys
try:
    r = json.load(open(sys.argv[1]))
except (OSError, ValueError) as error:
    print(f"FAIL master.json unreadable: {error}")
    sys.exit()
m, s = r["master"], r["sync_answer"]
print(f"INFO {r['late_chunks']} of {r['chunks']} chunks late ({r['late_chunk_share'] * 100:.3f} %), "
      f"{r['syncs_late_beyond_a_tick']} of {r['syncs_answered']} SYNCs answered late by more than one tick, "
      f"{r['syncs_late_in_ticks']} later than one tick after their arrival "
      f"({s['tick_s'] * 1e6:.0f} us of wall time; p99 {s['p99_us']:.0f} us, max {s['max_us']:.0f} us), "
      f"in drive time at most {r['sync_drive_ticks_late_max']} tick(s) late, frames lost {r['frames_lost']}, "
      f"{m['tpdo4_received']} TPDO4, following error peak {m['following_error_peak_rad'] * 1e3:.1f} mrad")
if not m["finished"]:
    print(f"FAIL the CSP master got {m['tpdo4_received']} SYNC TPDOs, not one per SYNC of the run")
if m["drive_fault"] or m["teardown_error"]:
    print(f"FAIL the drive faulted or did not answer at the end: {m['teardown_error']}")
if r["late_chunk_share"] > 0.001:
    print(f"FAIL {r['late_chunk_share'] * 100:.3f} % of the chunks late (at most 0.1 %)")
if r["syncs_late_beyond_a_tick"] or r["sync_drive_ticks_late_max"] > 1:
    print(f"FAIL {r['syncs_late_beyond_a_tick']} SYNCs answered late by more than one velocity tick "
          f"(in drive time at most {r['sync_drive_ticks_late_max']} ticks late)")
if r["frames_lost"]:
    print(f"FAIL {r['frames_lost']} frames lost in the CSP run")
EOF
)
fail_on_lines "$master_summary"

# timings from the guest's uptime stamps (console.log, guest.log)
stamp() { sed -n "s/.*\[\([0-9.]*\) s\] $1.*/\1/p" "$2" 2> /dev/null | head -n 1 || true; }
boot_s=$(stamp "host root mounted" "$OUT/console.log")
session_s=$(stamp "session done" "$OUT/guest.log")
overruns=$(tr '\r' '\n' < "$OUT/emulator.err" 2> /dev/null | grep -o 'overruns [0-9]*' | tail -n 1 || true)

echo "socketcan: ---- summary ($OUT)"
echo "  kernel        $(cat "$KDIR/release") ($(basename "$KDIR")), QEMU TCG -smp 2 -m 2048"
echo "  timings       VM total ${vm_s} s; guest boot to chroot ${boot_s:-?} s;" \
    "emulator start $(cat "$OUT/emulator-start.s" 2> /dev/null || echo ?) s;" \
    "tuner $(cat "$OUT/tuner.s" 2> /dev/null || echo ?) s; session ${session_s:-?} s (guest uptime at end)"
echo "  exit codes    qemu $qemu_rc, guest $(rc_of guest), tuner $(rc_of tuner), emulator $(rc_of emulator)," \
    "candump $(rc_of candump)"
echo "  candump       $frames frames, $stream stream frames (id $STREAM_ID), $drops drop reports"
echo "  emulator      pacing $PACING, ${overruns:-overruns ?}"
echo "  load          CPU hogs in the guest used $(cat "$OUT/hogs-cpu.s" 2> /dev/null || echo ?) CPU s;" \
    "kernel backlog drops $backlog_drops"
sed -n 's/^INFO /  source        /p' <<< "$source_summary"
sed -n 's/^INFO /  CSP master    /p' <<< "$master_summary"
sed -n 's/^INFO /  report        /p' <<< "$report_summary"
if [ ${#failures[@]} -gt 0 ]; then
    echo "socketcan: FAIL"
    for f in "${failures[@]}"; do echo "  - $f"; done
    for name in console.log tuner.err emulator.err master.err guest.log; do
        if [ -s "$OUT/$name" ]; then
            echo "  --- last lines of $name"
            tr '\r' '\n' < "$OUT/$name" | grep -v '^\s*$' | tail -n 8 | sed 's/^/    /'
        fi
    done
    echo "socketcan: logs in $OUT"
    exit 1
fi
echo "socketcan: PASS"
