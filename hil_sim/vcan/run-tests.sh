#!/usr/bin/env bash
# Run the real-SocketCAN tests (pytest -m vcan tests/vcan) on vcan0/vcan1: natively where the kernel has
# vcan, otherwise in a virtme-ng guest (Debian kernel, software emulation) that sees this repo read-only.
#
# Usage: bash hil_sim/vcan/run-tests.sh [extra pytest args, e.g. -k candump]
# Env:   CANGRIP_VCAN_MODE=auto|native|vm   (default auto: native if vcan can be had here, else vm)
#        CANGRIP_VCAN_RESULTS=DIR            where vcan.xml, pytest.log, vng.log go (default: a new temp dir)
#        CANGRIP_VCAN_KERNEL=/boot/vmlinuz-X guest kernel (default: newest /boot/vmlinuz-*-amd64)
#        CANGRIP_VCAN_TIMEOUT_S=3600         kill the guest after this many seconds
#        CANGRIP_VCAN_NO_INSTALL=1           never apt-get / pip install; fail if something is missing
# Exit:  pytest's own status (from inside the guest), or 2 with a one-line reason if it could not run.
# Needs no TTY and no stdin (CI runs it with neither).
set -uo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
VENV_PY="$ROOT/.venv/bin/python"
MODE=${CANGRIP_VCAN_MODE:-auto}
TIMEOUT_S=${CANGRIP_VCAN_TIMEOUT_S:-3600}
RES=${CANGRIP_VCAN_RESULTS:-$(mktemp -d "${TMPDIR:-/tmp}/cangrip-vcan.XXXXXX")}
mkdir -p "$RES" && RES=$(cd "$RES" && pwd)
IFACES=(vcan0 vcan1)
T_START=$(date +%s.%N)

say() { echo "vcan: $*"; }
die() { echo "vcan: FAILED: $*" >&2; exit 2; }
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }

[ -x "$VENV_PY" ] || die "no project venv at $ROOT/.venv (run tests/run.sh first, it makes one)"
case "$MODE" in auto|native|vm) ;; *) die "CANGRIP_VCAN_MODE=$MODE: expected auto, native or vm" ;; esac

if [ "$(id -u)" = 0 ]; then SUDO=(); else SUDO=(sudo -n); fi

# The pytest command, the same natively and in the guest (one process for every vcan test: the imports
# alone take ~15-50 s under emulation). The repo is read-only in the guest: no cache, no .pyc writes.
# Hypothesis' plugin is not needed here and is more than half of pytest's start-up (9p reads are slow).
# --durations: every run shows where the guest's time goes (each test's setup, call and teardown).
PYTEST_ARGS=(-m vcan tests/vcan -q -p no:cacheprovider -p no:hypothesispytest --durations=15
             "--junitxml=$RES/vcan.xml" "$@")

summary_line() {  # the last pytest summary line of a log ("== 12 passed, 1 skipped in 3.2s ==")
  grep -E '(passed|failed|error|skipped|no tests ran|deselected)' "$1" 2>/dev/null | tail -n 1
}

# ---------------------------------------------------------------------------------------------- native

CREATED=()
cleanup_native() {
  local i
  for i in "${CREATED[@]}"; do "${SUDO[@]}" ip link delete dev "$i" 2>/dev/null || true; done
}

native_up() {  # 0 if every interface in IFACES exists and is up (creating the missing ones), else 1
  "$VENV_PY" -c 'import socket; socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()' \
    2>/dev/null || return 1
  local i
  for i in "${IFACES[@]}"; do
    if [ ! -e "/sys/class/net/$i" ]; then
      "${SUDO[@]}" modprobe vcan 2>/dev/null || true  # may be built in
      "${SUDO[@]}" ip link add dev "$i" type vcan 2>/dev/null || return 1
      CREATED+=("$i")
      "${SUDO[@]}" ip link set "$i" mtu 72 2>/dev/null || true  # CAN FD capable
    fi
    "${SUDO[@]}" ip link set up "$i" 2>/dev/null || return 1
  done
  return 0
}

run_native() {
  trap cleanup_native EXIT
  local missing
  missing=$(for t in candump cansend canplayer cangen; do command -v "$t" >/dev/null || echo "$t"; done)
  if [ -n "$missing" ] && [ -z "${CANGRIP_VCAN_NO_INSTALL:-}" ] && [ ${#SUDO[@]} = 0 ]; then
    say "installing can-utils (missing: $(echo $missing))"
    { apt-get -o DPkg::Lock::Timeout=300 update &&
      DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=300 install -y can-utils; } \
      >"$RES/apt.log" 2>&1 </dev/null || say "could not install can-utils (see $RES/apt.log); those tests skip"
  fi
  say "native SocketCAN: ${IFACES[*]} up; running pytest ${PYTEST_ARGS[*]}"
  local t0 t1 rc
  t0=$(date +%s.%N)
  (cd "$ROOT" && "$VENV_PY" -m pytest "${PYTEST_ARGS[@]}") </dev/null 2>&1 | tee "$RES/pytest.log"
  rc=${PIPESTATUS[0]}
  t1=$(date +%s.%N)
  say "guest: none (native); pytest $(elapsed "$t0" "$t1") s; results in $RES"
  say "pytest: $(summary_line "$RES/pytest.log")"
  exit "$rc"
}

# ---------------------------------------------------------------------------------------------- VM

apt_install() {  # apt_install PKG...: install Debian packages once, or fail loudly
  [ -z "${CANGRIP_VCAN_NO_INSTALL:-}" ] || die "missing $* and CANGRIP_VCAN_NO_INSTALL is set"
  [ ${#SUDO[@]} = 0 ] || die "missing $* and not root (apt-get install -y $*)"
  say "installing $* (apt-get, log in $RES/apt.log)"
  if [ -z "${APT_UPDATED:-}" ]; then
    apt-get -o DPkg::Lock::Timeout=300 update >>"$RES/apt.log" 2>&1 </dev/null \
      || die "apt-get update failed: $(tail -n 1 "$RES/apt.log")"
    APT_UPDATED=1
  fi
  DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=300 install -y "$@" \
    >>"$RES/apt.log" 2>&1 </dev/null \
    || die "apt-get install $* failed: $(tail -n 1 "$RES/apt.log")"
}

pick_kernel() {  # prints the guest kernel image path
  if [ -n "${CANGRIP_VCAN_KERNEL:-}" ]; then echo "$CANGRIP_VCAN_KERNEL"; return; fi
  ls /boot/vmlinuz-*-amd64 2>/dev/null | sort -V | tail -n 1
}

vm_prepare() {
  local pkgs=()
  command -v qemu-system-x86_64 >/dev/null || pkgs+=(qemu-system-x86)
  [ -n "$(pick_kernel)" ] || pkgs+=(linux-image-amd64)
  command -v candump >/dev/null && command -v canplayer >/dev/null || pkgs+=(can-utils)
  command -v busybox >/dev/null || pkgs+=(busybox-static)
  [ ${#pkgs[@]} = 0 ] || apt_install "${pkgs[@]}"
  if [ ! -x "$ROOT/.venv/bin/vng" ]; then
    [ -z "${CANGRIP_VCAN_NO_INSTALL:-}" ] || die "no $ROOT/.venv/bin/vng and CANGRIP_VCAN_NO_INSTALL is set"
    say "installing virtme-ng into $ROOT/.venv"
    "$VENV_PY" -m pip install -q 'virtme-ng>=1.30' >"$RES/pip.log" 2>&1 </dev/null \
      || die "pip install virtme-ng failed: $(tail -n 1 "$RES/pip.log")"
  fi
  KERNEL=$(pick_kernel)
  [ -n "$KERNEL" ] || die "no guest kernel /boot/vmlinuz-*-amd64 even after apt-get install linux-image-amd64"
  [ -r "$KERNEL" ] || die "guest kernel $KERNEL does not exist or is not readable"
  KVER=${KERNEL##*/vmlinuz-}
  ls "/lib/modules/$KVER/kernel/drivers/net/can/vcan.ko"* >/dev/null 2>&1 \
    || die "kernel $KVER has no vcan module under /lib/modules/$KVER (need CONFIG_CAN_VCAN=m)"
}

warm_bytecode() {  # compile the repo's Python here, into the __pycache__ folders the guest will read
  # The guest sees the repo read-only, so every module without a .pyc is compiled from source by each fresh
  # interpreter there (slow under emulation; PYTHONDONTWRITEBYTECODE or a fresh clone leaves none). compileall
  # writes the project's .pyc files; pytest --collect-only writes its assertion-rewritten test modules
  # (pytest reads those even where it may not write). Both are keyed on the sources' mtime and size: an
  # edited file is compiled again, here or in the guest.
  # (compileall skips symlinks: cangrip/'s subpackages are compiled where they are)
  (cd "$ROOT" && "$VENV_PY" -m compileall -q -j 0 cangrip dbc firmware_py host hil_sim &&
   env -u PYTHONDONTWRITEBYTECODE "$VENV_PY" -m pytest --collect-only -q -m vcan tests/vcan -p no:cacheprovider \
     -p no:hypothesispytest) \
    >"$RES/bytecode-warm.log" 2>&1 </dev/null
}

warm_numba() {  # compile the plant's numba kernel here, into the cache the guest will read
  # The guest would compile it itself (LLVM under software emulation: about 5 minutes). NUMBA_CPU_NAME=generic
  # makes numba key its cache on a generic x86-64 CPU instead of this host's model, which the emulated CPU
  # is not, so the guest (given the same setting) loads this host's compiled kernel. One step of a plant
  # built for the scenario the system test runs compiles exactly the kernels its runs need (the same cache
  # index as a whole run's, 8 s instead of 17 here). It runs while the guest boots; the guest script waits
  # for its status file before it starts pytest.
  local t0 t1 rc
  t0=$(date +%s.%N)
  warm_bytecode || say "could not precompile the repo's Python (see $RES/bytecode-warm.log): the guest compiles it"
  (cd "$ROOT" && NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR="$RES/numba-cache" "$VENV_PY" -c '
import numpy as np
from cangrip.hil_sim.plant_map import build_plant
from cangrip.hil_sim.scenario import load_scenario
plant = build_plant(load_scenario("quick"))[0]
plant.step([np.zeros(3)] * plant.n)
') >"$RES/numba-warm.log" 2>&1 </dev/null
  rc=$?
  t1=$(date +%s.%N)
  echo "$rc $(elapsed "$t0" "$t1")" >"$RES/numba-warm.status"
}

write_guest_script() {  # the guest runs this; it leaves rc, times and logs in $RES (the rwdir)
  local args r root py
  # pytest's tmp_path folders go to the rwdir too: a failed run's logs can be read on the host afterwards
  args=$(printf '%q ' "${PYTEST_ARGS[@]}" --basetemp "$RES/pytest-tmp")
  r=$(printf '%q' "$RES"); root=$(printf '%q' "$ROOT"); py=$(printf '%q' "$VENV_PY")
  cat >"$RES/guest.sh" <<EOF
#!/bin/bash
# generated by hil_sim/vcan/run-tests.sh; runs inside the virtme-ng guest
cut -d' ' -f1 /proc/uptime >$r/guest-boot-s
(
  modprobe vcan || exit 1
  # an emulated CPU falls behind a replay: let sockets queue ~9000 frames instead of ~200
  sysctl -q -w net.core.rmem_default=8388608 net.core.rmem_max=8388608 || true
  for i in ${IFACES[*]}; do
    ip link add dev \$i type vcan && ip link set \$i mtu 72 && ip link set up \$i || exit 1
  done
  ip -details link show type vcan
) >$r/bringup.log 2>&1 || {
  echo "vcan bring-up failed in the guest: \$(tail -n 1 $r/bringup.log)" >$r/guest-error; exit 3; }
cd $root || { echo "the guest cannot see the repo at $root" >$r/guest-error; exit 4; }
# the host compiles the plant's kernel meanwhile (warm_numba): wait for it (it usually ends before the boot)
for i in \$(seq 600); do [ -e $r/numba-warm.status ] && break; sleep 1; done
t0=\$(cut -d' ' -f1 /proc/uptime)
# numba caches compiled kernels beside the sources, which are read-only in the guest: use the rwdir, where
# the host has put the plant's kernel compiled for a generic CPU (warm_numba)
NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=$r/numba-cache PYTHONDONTWRITEBYTECODE=1 PATH=$root/.venv/bin:\$PATH $py -m pytest $args </dev/null 2>&1 | tee $r/pytest.log
rc=\${PIPESTATUS[0]}
t1=\$(cut -d' ' -f1 /proc/uptime)
echo "\$t0 \$t1" >$r/guest-pytest-s
echo \$rc >$r/rc
sync
exit \$rc
EOF
}

run_vm() {
  # the guest sees the host's filesystem, except these, which virtme-ng replaces by empty tmpfs mounts
  local hidden
  for hidden in /run /var/tmp /var/cache /var/log /var/lib/private /var/lib/apt /dev/shm; do
    case "$ROOT/" in "$hidden"/*) die "repo $ROOT is under $hidden, which the virtme-ng guest cannot see" ;; esac
  done
  vm_prepare
  write_guest_script
  rm -f "$RES/rc" "$RES/guest-error" "$RES/guest-boot-s" "$RES/guest-pytest-s" "$RES/numba-warm.status"
  warm_numba &
  local warm_pid=$!
  say "booting $KERNEL under emulation (virtme-ng, no KVM); results in $RES"
  local t0 t1 vng_rc rc
  t0=$(date +%s.%N)
  # virtme-ng calls virtme-run from PATH; --rwdir is the only folder the guest can write back to.
  PATH="$ROOT/.venv/bin:$PATH" timeout --kill-after=20 "$TIMEOUT_S" \
    "$ROOT/.venv/bin/vng" --disable-kvm --force-9p -r "$KERNEL" --rwdir "$RES" \
    --exec "bash $(printf '%q' "$RES/guest.sh")" </dev/null 2>&1 | tee "$RES/vng.log"
  vng_rc=${PIPESTATUS[0]}
  t1=$(date +%s.%N)
  wait "$warm_pid"
  local warm warm_rc warm_s
  read -r warm_rc warm_s <"$RES/numba-warm.status" 2>/dev/null || warm_rc=none
  if [ "$warm_rc" = 0 ]; then
    warm="plant kernel and the repo's bytecode compiled on the host in ${warm_s} s, during the boot"
  else
    warm="the host could not compile the plant kernel (see $RES/numba-warm.log): the guest compiled it"
  fi
  [ ! -s "$RES/guest-error" ] || die "$(cat "$RES/guest-error")"
  if [ ! -s "$RES/rc" ]; then
    [ "$vng_rc" = 124 ] && die "the guest did not finish within ${TIMEOUT_S} s (see $RES/vng.log)"
    die "the guest never reported pytest's status (vng exit $vng_rc; boot failed?): $(tail -n 1 "$RES/vng.log")"
  fi
  rc=$(cat "$RES/rc")
  local boot tests
  boot=$(cat "$RES/guest-boot-s" 2>/dev/null || echo '?')
  tests=$(awk '{ printf "%.1f", $2 - $1 }' "$RES/guest-pytest-s" 2>/dev/null || echo '?')
  say "total $(elapsed "$t0" "$t1") s: guest boot ${boot} s (kernel start to guest script), pytest ${tests} s" \
    "(imports included), the rest is qemu start, vcan bring-up and shutdown; $warm"
  say "pytest in the guest: $(summary_line "$RES/pytest.log") (exit $rc; vng exit $vng_rc);" \
    "whole script $(elapsed "$T_START" "$(date +%s.%N)") s"
  exit "$rc"
}

# ---------------------------------------------------------------------------------------------- main

case "$MODE" in
  native) native_up || die "native vcan not available here (kernel without CAN, or not root)"; run_native ;;
  vm) run_vm ;;
  auto) if native_up; then run_native; else cleanup_native; CREATED=(); run_vm; fi ;;
esac
