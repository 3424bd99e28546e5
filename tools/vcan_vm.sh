#!/usr/bin/env bash
# Run the project's vcan-marked tests on a real Linux vcan0, inside a QEMU VM.
#
# The host kernel may have no CAN support at all (no AF_CAN, no vcan module), so this boots
# Debian's own kernel under QEMU with virtme-ng (`vng`). The guest sees the host's whole
# filesystem read-only over 9p, so this checkout and its venv are used in place; only the
# output folder (out/vcan-vm/) is writable. Inside, vcan0 is created (CAN FD, mtu 72) and
#   python -m pytest -m vcan <the files that hold vcan tests>
# runs with HILBRIDGE_REQUIRE_VCAN=1, which makes a missing vcan0 an error instead of a skip.
#
# Which tests run is found on the host first (`pytest -m vcan --collect-only`), so any test
# marked @pytest.mark.vcan anywhere under tests/ is picked up without editing this script;
# the VM is then given exactly those node ids, so it imports only the test files that hold
# such tests (imports are slow there).
# It fails unless exactly the collected tests ran and passed there: none may fail, be skipped,
# or go missing, and zero collected is a failure too.
#
# See docs/ci.md for the measured timings and the reasons behind the choices below.
#
# usage: tools/vcan_vm.sh [options] [-- pytest args that select tests: paths, -k EXPR, ...]
#   --install-deps   install the Debian packages it needs (root, apt-get; idempotent) and exit
#   --python PATH    python of the venv to test with (default: .venv/bin/python, else python3)
#   --kernel PATH    kernel image to boot (default: newest /boot/vmlinuz-* that has vcan.ko)
#   --memory SIZE    guest memory, qemu syntax (default: 1G)
#   --cpus N         guest CPUs (default: 2)
#   --timeout SEC    hard limit for the whole VM run (default: 1500)
#   --test-timeout SEC  pytest-timeout per test inside the VM (default: 900; the VM is ~10x slow)
#   --shell CMD      run CMD in the VM (vcan0 up, cwd = checkout) instead of the tests
#   --no-cache       leave the standard library and venv on uncached 9p (to measure the gain)
# Results: out/vcan-vm/{console.log,pytest.log,junit.xml,summary.env}; exit 0 only on success.

set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SELF="$ROOT/tools/vcan_vm.sh"
OUT="$ROOT/out/vcan-vm"
# Debian packages the host needs: qemu and a kernel with vcan.ko to boot; the guest runs the
# host's own busybox (initramfs), modprobe and ip over the shared root filesystem.
DEBS=(qemu-system-x86 linux-image-amd64 busybox-static kmod iproute2 can-utils)
# 9p mount options virtme-ng's init uses, plus cache=loose: see remount_cached.
NINEP_OPTS="trans=virtio,version=9p2000.L,access=any,msize=512000"

log() { printf '[vcan-vm] %s\n' "$*"; }
die() {
	printf '[vcan-vm] ERROR: %s\n' "$*" >&2
	exit 1
}

# ------------------------------------------------------------------------------------------
# Host: Debian packages
# ------------------------------------------------------------------------------------------
missing_debs() {
	local p
	for p in "${DEBS[@]}"; do
		dpkg-query -W -f='${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed$' ||
			printf '%s\n' "$p"
	done
}

install_debs() {
	local missing
	mapfile -t missing < <(missing_debs)
	if ((${#missing[@]} == 0)); then
		log "Debian packages present: ${DEBS[*]}"
		return 0
	fi
	[[ $(id -u) == 0 ]] || die "missing Debian packages ${missing[*]}; as root run: apt-get install -y ${missing[*]}"
	log "installing Debian packages: ${missing[*]}"
	export DEBIAN_FRONTEND=noninteractive
	apt-get update -qq
	apt-get install -y -qq -o Dpkg::Options::=--force-confdef -o Dpkg::Options::=--force-confold \
		"${missing[@]}" >/dev/null
	mapfile -t missing < <(missing_debs)
	((${#missing[@]} == 0)) || die "apt-get did not install: ${missing[*]}"
	log "installed"
}

# Newest /boot/vmlinuz-* whose modules include vcan (the host may run a kernel without one).
pick_kernel() {
	local k v best=""
	while read -r k; do
		v=${k#/boot/vmlinuz-}
		compgen -G "/lib/modules/$v/kernel/drivers/net/can/vcan.ko*" >/dev/null && best=$k
	done < <(compgen -G '/boot/vmlinuz-*' | sort -V)
	[[ -n $best ]] || die "no /boot/vmlinuz-* with a vcan module; run: bash tools/vcan_vm.sh --install-deps"
	printf '%s\n' "$best"
}

# ------------------------------------------------------------------------------------------
# Guest (runs inside the VM as root; the host's / is mounted read-only)
# ------------------------------------------------------------------------------------------

# virtme-ng mounts 9p with no caching: every stat and read of a .py/.pyc is a round trip
# through the emulated virtio queue. Remounting the (read-only, unchanging) standard library
# and venv with cache=loose lets the guest page cache keep them: `import can` 15.7 s -> 3.2 s,
# `python -c pass` 3.5 s -> 1.0 s once warm (docs/ci.md). --rodir gave each its own 9p tag.
remount_cached() {
	local dir=$1 tag
	tag=$(awk -v p="$dir" '$2 == p && $3 == "9p" { print $1; exit }' /proc/mounts)
	if [[ -z $tag ]]; then
		log "$dir is not a 9p mount of its own; left uncached"
		return 0
	fi
	umount "$dir"
	if ! mount -t 9p -o "$NINEP_OPTS,cache=loose,ro" "$tag" "$dir"; then
		log "cache=loose refused for $dir; mounting it uncached"
		mount -t 9p -o "$NINEP_OPTS,ro" "$tag" "$dir"
	fi
}

guest_main() {
	# shellcheck disable=SC1091  # written by the host side, see host_main
	source "$OUT/guest.env"
	export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
	echo setup >"$OUT/guest.stage"
	log "guest: kernel $(uname -r), $(nproc) CPUs, $(awk '/MemTotal/ { print int($2 / 1024) }' /proc/meminfo) MiB, booted in $(cut -d' ' -f1 /proc/uptime) s"
	modprobe vcan
	ip link add dev vcan0 type vcan
	ip link set vcan0 mtu 72 # CANFD_MTU: without it CAN FD frames are refused (EINVAL)
	ip link set up vcan0
	log "guest: $(ip -brief link show vcan0)"
	local d
	for d in "${CACHE_DIRS[@]}"; do remount_cached "$d"; done

	# The guest's / is read-only and /tmp is a tmpfs overlay (gone at power-off).
	export HILBRIDGE_REQUIRE_VCAN=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
	export TMPDIR=/tmp MPLCONFIGDIR=/tmp/matplotlib MPLBACKEND=Agg
	# The devices' numpy path (bit-identical to the compiled kernels): under software emulation
	# numba's import, LLVM's start and the kernels' compilation (its cache is not usable on the
	# read-only checkout) kept a node from starting for over 85 s, past the rig's boot allowance.
	export HILBRIDGE_KERNELS=${HILBRIDGE_KERNELS:-numpy}
	cd "$ROOT"
	echo run >"$OUT/guest.stage"
	local rc=0 t0=$SECONDS
	if [[ $MODE == shell ]]; then
		bash -c "$SHELL_CMD" || rc=$?
	else
		# -p no:cacheprovider: the checkout is read-only here. pytest's own rewritten test
		# modules come precompiled from the host collection run (tests/__pycache__).
		"$PY" -m pytest -m vcan -p no:cacheprovider -v --durations=10 \
			--timeout="$TEST_TIMEOUT" --junitxml="$OUT/junit.xml" "${GUEST_OPTS[@]}" \
			"${TEST_IDS[@]}" 2>&1 | tee "$OUT/pytest.log" || rc=${PIPESTATUS[0]}
	fi
	log "guest: ran in $((SECONDS - t0)) s, exit code $rc"
	echo "$rc" >"$OUT/guest.rc"
	echo 'done' >"$OUT/guest.stage"
	exit "$rc"
}

# ------------------------------------------------------------------------------------------
# Host
# ------------------------------------------------------------------------------------------
usage() {
	sed -n '/^# usage:/,/^# Results:/p' "$SELF" | sed 's/^# \{0,1\}//'
	exit "${1:-0}"
}

junit_counts() { # -> "passed failed errors skipped" from a pytest junit xml
	"$PY" - "$1" <<'EOF'
import sys
import xml.etree.ElementTree as ET

root = ET.parse(sys.argv[1]).getroot()
suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
n = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
passed = n["tests"] - n["failures"] - n["errors"] - n["skipped"]
print(passed, n["failures"], n["errors"], n["skipped"])
EOF
}

host_main() {
	local py="" kernel="" memory=1G cpus=2 timeout_s=1500 test_timeout=900 mode=pytest shell_cmd=""
	local cache=1
	local -a pytest_args=()
	while (($#)); do
		case $1 in
		--install-deps)
			install_debs
			exit 0
			;;
		--python) py=$2 && shift ;;
		--kernel) kernel=$2 && shift ;;
		--memory) memory=$2 && shift ;;
		--cpus) cpus=$2 && shift ;;
		--timeout) timeout_s=$2 && shift ;;
		--test-timeout) test_timeout=$2 && shift ;;
		--shell) mode=shell && shell_cmd=$2 && shift ;;
		--no-cache) cache=0 ;;
		-h | --help) usage 0 ;;
		--)
			shift
			pytest_args=("$@")
			break
			;;
		*) printf 'unknown option %q\n\n' "$1" >&2 && usage 2 ;;
		esac
		shift
	done

	# --- what to run with -------------------------------------------------------------------
	if [[ -z $py ]]; then
		if [[ -x $ROOT/.venv/bin/python ]]; then py=$ROOT/.venv/bin/python; else py=$(command -v python3); fi
	fi
	PY=$py
	local -a missing
	mapfile -t missing < <(missing_debs)
	((${#missing[@]} == 0)) || die "missing Debian packages ${missing[*]}; run: bash tools/vcan_vm.sh --install-deps"
	[[ -n $kernel ]] || kernel=$(pick_kernel)
	[[ -r $kernel ]] || die "cannot read kernel image $kernel"
	local vng
	vng=$(dirname "$PY")/vng
	[[ -x $vng ]] || vng=$(command -v vng) || die "no vng next to $PY or on PATH; run: $PY -m pip install virtme-ng"
	# vng starts the VM by running `virtme-run` from PATH: make that the one beside it.
	PATH="$(dirname "$vng"):$PATH"
	local prefix stdlib
	read -r prefix stdlib < <("$PY" -c 'import sys, sysconfig; print(sys.prefix, sysconfig.get_path("stdlib"))') ||
		die "$PY does not run"
	"$PY" -c 'import can, pytest, pytest_timeout' 2>/dev/null ||
		die "$PY lacks python-can/pytest/pytest-timeout; run: $PY -m pip install -e '.[dev]'"
	log "python $PY (venv $prefix, standard library $stdlib)"
	# vng hands these paths to a shell unquoted: refuse what would be split.
	[[ "$ROOT$prefix$stdlib" != *[[:space:]]* ]] || die "paths with spaces are not supported: $ROOT, $prefix, $stdlib"
	log "kernel $kernel, vng $vng ($("$vng" --version 2>&1 | head -n1))"

	# --- which tests: collected on the host, where imports are fast -------------------------
	local t0=$SECONDS collect_out collect_rc=0
	local -a node_ids=() test_files=() guest_opts=()
	local expected=0
	if [[ $mode == pytest ]]; then
		collect_out=$(cd "$ROOT" && env -u HILBRIDGE_REQUIRE_VCAN "$PY" -m pytest -m vcan --collect-only -q \
			-p no:cacheprovider "${pytest_args[@]}" 2>&1) || collect_rc=$?
		mapfile -t node_ids < <(grep -E '^[^ ]+\.py::' <<<"$collect_out" || true)
		mapfile -t test_files < <(printf '%s\n' "${node_ids[@]}" | sed -n 's/::.*//p' | sort -u)
		if ((${#node_ids[@]} == 0)); then
			printf '%s\n' "$collect_out" | tail -n 20
			die "no vcan tests collected (pytest -m vcan --collect-only exit $collect_rc)"
		fi
		((collect_rc == 0)) || {
			printf '%s\n' "$collect_out" | tail -n 30
			die "collecting the vcan tests failed (exit $collect_rc)"
		}
		expected=${#node_ids[@]}
		log "$expected vcan tests in ${#test_files[@]} files: ${test_files[*]} (collected in $((SECONDS - t0)) s)"
		# Compile the checkout so the read-only guest loads .pyc instead of compiling every run
		# (pip compiled the venv at install; the collection above compiled the test modules).
		"$PY" -m compileall -q -j 0 "$ROOT/protocols" "$ROOT/firmware_sim" "$ROOT/bridge" "$ROOT/tests" >/dev/null ||
			log "compileall reported problems (not fatal: the guest then compiles in memory)"

		# hypothesis' pytest plugin alone costs ~12 s of imports per pytest start in the VM: leave
		# it out unless a selected test file (or the conftest) uses hypothesis.
		(cd "$ROOT" && grep -qs hypothesis "${test_files[@]}" tests/conftest.py) ||
			guest_opts+=(-p no:hypothesispytest)
	fi

	# --- the guest's instructions -------------------------------------------------------------
	rm -rf "$OUT"
	mkdir -p "$OUT"
	local -a cache_dirs=() rodirs=() d
	for d in "$stdlib" "$prefix"; do
		case $d in / | /usr | /usr/local | /opt | /root | /home | /tmp | /var | /etc) continue ;; esac
		((cache == 1)) || continue
		[[ " ${cache_dirs[*]} " == *" $d "* ]] && continue
		cache_dirs+=("$d")
		rodirs+=(--rodir "$d")
	done
	MODE=$mode SHELL_CMD=$shell_cmd TEST_TIMEOUT=$test_timeout
	CACHE_DIRS=("${cache_dirs[@]}") TEST_IDS=("${node_ids[@]}") GUEST_OPTS=("${guest_opts[@]}")
	declare -p ROOT OUT PY MODE SHELL_CMD TEST_TIMEOUT CACHE_DIRS TEST_IDS GUEST_OPTS >"$OUT/guest.env"

	# --- boot -----------------------------------------------------------------------------------
	# No KVM: it is there but fails in this nested setup ("failed to set MSR 0x10a"), so TCG.
	local guest_cmd vng_rc=0
	guest_cmd="bash $(printf '%q' "$SELF") --guest $(printf '%q' "$OUT")"
	log "booting the VM (software emulation: ~25 s to boot, then ~10x slower than the host)"
	t0=$SECONDS
	timeout --kill-after=30 "$timeout_s" "$vng" --disable-kvm --run "$kernel" --user root \
		--memory "$memory" --cpus "$cpus" --rwdir "$OUT" "${rodirs[@]}" -- "$guest_cmd" \
		</dev/null 2>&1 | tee "$OUT/console.log" || vng_rc=${PIPESTATUS[0]}
	local vm_s=$((SECONDS - t0))
	log "VM exited with code $vng_rc after $vm_s s"

	# --- verdict ------------------------------------------------------------------------------
	local stage
	stage=$(cat "$OUT/guest.stage" 2>/dev/null || echo none)
	((vng_rc != 124 && vng_rc != 137)) || die "the VM ran over --timeout $timeout_s s (guest stage: $stage)"
	case $stage in
	none) die "the VM did not start or never ran the guest script (vng exit $vng_rc); see $OUT/console.log" ;;
	setup) die "the VM started but setting up vcan0 failed (vng exit $vng_rc); see $OUT/console.log" ;;
	run) die "the guest died while running (vng exit $vng_rc); see $OUT/console.log" ;;
	esac
	local guest_rc
	guest_rc=$(cat "$OUT/guest.rc")
	if [[ $mode == shell ]]; then
		log "shell command exit code $guest_rc"
		exit "$guest_rc"
	fi
	[[ -s $OUT/junit.xml ]] || die "pytest in the VM wrote no junit.xml (exit $guest_rc)"
	local passed failed errors skipped
	read -r passed failed errors skipped < <(junit_counts "$OUT/junit.xml")
	cat >"$OUT/summary.env" <<EOF
VCAN_EXPECTED=$expected
VCAN_PASSED=$passed
VCAN_FAILED=$((failed + errors))
VCAN_SKIPPED=$skipped
VCAN_VM_SECONDS=$vm_s
EOF
	log "in the VM: $passed passed, $((failed + errors)) failed, $skipped skipped of $expected collected on the host (VM $vm_s s)"
	local problem=""
	((guest_rc == 0)) || problem="pytest exit code $guest_rc"
	((failed + errors == 0)) || problem="${problem:+$problem; }$((failed + errors)) failed"
	((skipped == 0)) || problem="${problem:+$problem; }$skipped skipped (vcan tests must run in the VM)"
	((passed == expected)) || problem="${problem:+$problem; }$passed passed but $expected were collected"
	[[ -z $problem ]] || die "vcan tests in the VM: $problem"
	log "OK: all $expected vcan tests passed on a real vcan0"
}

if [[ ${1:-} == --guest ]]; then
	OUT=$2
	guest_main
else
	host_main "$@"
fi
