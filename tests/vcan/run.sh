#!/usr/bin/env bash
# tests/vcan/run.sh: run the vcan tests inside a throw-away VM that brings its own kernel.
#
# The host's kernel (here and in CI) has no CAN support, so this boots Debian's kernel under QEMU
# (TCG) with an initramfs holding busybox, the CAN modules, can-utils' cansend/candump and the
# test binaries; the VM's /init (tests/vcan/init.sh) creates vcan0, runs the tests and prints
#   RATEBENCH-VCAN-RESULT exit=<n>
# on the serial console. This script prints the VM's output, and exits with <n>. When it cannot
# run (no QEMU, no kernel package, no result line) it says why and exits non-zero: it never passes
# without having run the tests.
#
# Usage: bash tests/vcan/run.sh            (from any directory; as root it installs what is missing)
# Environment:
#   RATEBENCH_VCAN_TIMEOUT  seconds the VM may run (default 300)
#   RATEBENCH_VCAN_PROFILE  cargo profile of the test binaries (default release)
#   RATEBENCH_VCAN_ACCEL    QEMU accelerator (default tcg; /dev/kvm here is not real hardware
#                           virtualisation and an unmodified kernel hangs under kvm)
# Cache: tests/vcan/work/ (git-ignored) keeps the kernel package and its unpacked files.
set -euo pipefail

# The test binaries run in the VM, each as `<bin> --ignored --test-threads=1`: PACKAGE:TARGET
# pairs (the test target tests/<TARGET>.rs of PACKAGE). Every tests/tests/vcan_*.rs and
# devices/tests/vcan*.rs must be listed here; target names must be unique.
VCAN_TEST_TARGETS=(ratebench-system-tests:vcan_can ratebench-system-tests:vcan_loop ratebench-devices:vcan)

# Kernel modules, in load order; their dependencies are checked below to lie within this list.
VCAN_MODULES=(can can-raw can-dev vcan)
VCAN_MODULE_PATHS=(
    kernel/net/can/can.ko
    kernel/net/can/can-raw.ko
    kernel/drivers/net/can/dev/can-dev.ko
    kernel/drivers/net/can/vcan.ko
)
VCAN_IFACE=vcan0
VM_TIMEOUT="${RATEBENCH_VCAN_TIMEOUT:-300}"
VM_ACCEL="${RATEBENCH_VCAN_ACCEL:-tcg}"
# The tests run in real time inside an emulated machine (TCG is many times slower than the host):
# built optimised, the virtual bench and the service keep up there; in a debug build they do not.
VM_CARGO_PROFILE="${RATEBENCH_VCAN_PROFILE:-release}"

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
work="$here/work"
mkdir -p "$work"
# One run at a time per work tree: the cache and the initramfs are shared.
if command -v flock >/dev/null; then
    exec 9>"$work/.lock"
    flock 9
fi

say() { printf 'vcan-vm: %s\n' "$*" >&2; }
die() {
    say "CANNOT RUN the vcan tests: $*"
    exit 2
}

# in_list NEEDLE ITEM...: whether NEEDLE is one of the ITEMs.
in_list() {
    local needle="$1" item
    shift
    for item in "$@"; do
        [ "$item" = "$needle" ] && return 0
    done
    return 1
}

# --- tools -----------------------------------------------------------------------------------

apt_updated=0
apt_install() {
    [ "$(id -u)" -eq 0 ] || die "missing packages $*; install them: apt-get install -y --no-install-recommends $*"
    command -v apt-get >/dev/null || die "missing packages $* and no apt-get to install them"
    if [ "$apt_updated" -eq 0 ]; then
        say "apt-get update"
        apt-get update -qq >&2 || die "apt-get update failed"
        apt_updated=1
    fi
    say "apt-get install -y --no-install-recommends $*"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >&2 \
        || die "apt-get install $* failed"
}

missing=()
command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
# busybox-static: the VM's only shell and tools; a dynamic busybox would work too, but the
# static one has depmod/modprobe/ip/cpio built in on every Debian.
[ -x /bin/busybox ] && dpkg-query -W -f='${Status}' busybox-static 2>/dev/null | grep -q 'ok installed' \
    || missing+=(busybox-static)
command -v cansend >/dev/null && command -v candump >/dev/null || missing+=(can-utils)
command -v xz >/dev/null || missing+=(xz-utils)
command -v gzip >/dev/null || missing+=(gzip)
if [ "${#missing[@]}" -gt 0 ]; then
    apt_install "${missing[@]}"
fi
command -v qemu-system-x86_64 >/dev/null || die "qemu-system-x86_64 not found after install"
command -v cargo >/dev/null || die "cargo not found"
command -v ldd >/dev/null || die "ldd not found (package libc-bin)"
busybox=/bin/busybox
[ -x "$busybox" ] || die "$busybox not found (package busybox-static)"

# --- the kernel package ----------------------------------------------------------------------

kernel_abi() {
    apt-cache depends linux-image-amd64 2>/dev/null \
        | sed -n 's/^ *Depends: linux-image-\(.*\)-amd64$/\1/p' | head -n 1
}
abi="$(kernel_abi)"
if [ -z "$abi" ] && [ "$(id -u)" -eq 0 ] && [ "$apt_updated" -eq 0 ]; then
    say "apt-cache knows no linux-image-amd64: apt-get update"
    apt-get update -qq >&2 || die "apt-get update failed"
    apt_updated=1
    abi="$(kernel_abi)"
fi
[ -n "$abi" ] || die "cannot tell the kernel ABI: 'apt-cache depends linux-image-amd64' names no linux-image-<abi>-amd64"
kpkg="linux-image-$abi-amd64"
krel="$abi-amd64" # the kernel release: its /boot/vmlinuz-* and /lib/modules/* name
shopt -s nullglob
debs=("$work/${kpkg}_"*.deb)
if [ "${#debs[@]}" -eq 0 ]; then
    say "downloading $kpkg (about 70 MB; cached in $work)"
    download() { (cd "$work" && apt-get download -o APT::Sandbox::User=root "$kpkg" >&2); }
    if ! download; then
        # An old package list may name a version the mirror no longer has.
        if [ "$(id -u)" -ne 0 ] || [ "$apt_updated" -ne 0 ]; then
            die "apt-get download $kpkg failed"
        fi
        say "apt-get download failed: apt-get update, then once more"
        apt-get update -qq >&2 || die "apt-get update failed"
        apt_updated=1
        download || die "apt-get download $kpkg failed"
    fi
    debs=("$work/${kpkg}_"*.deb)
    [ "${#debs[@]}" -gt 0 ] || die "apt-get download $kpkg left no .deb in $work"
    # Older kernels' packages and files are of no further use.
    for old in "$work"/linux-image-*.deb; do
        [ "$old" = "${debs[0]}" ] || rm -f "$old"
    done
    find "$work" -maxdepth 1 -name 'kernel-*' ! -name "kernel-$abi" -exec rm -rf {} +
fi
shopt -u nullglob
deb="${debs[0]}"

# Cuts the XZ payload out of a bzImage and decompresses it to an ELF vmlinux.
extract_vmlinux() {
    local bzimage="$1" out="$2" off status
    off="$(LC_ALL=C grep -obUaP '\xfd7zXZ\x00' "$bzimage" | head -n 1 | cut -d: -f1)" || true
    [ -n "$off" ] || return 1
    # Only xz's status counts: tail is cut off by SIGPIPE when xz stops after the stream.
    set +o pipefail
    tail -c +"$((off + 1))" "$bzimage" | xz -dc --single-stream >"$out" 2>/dev/null
    status=$?
    set -o pipefail
    [ "$status" -eq 0 ] && [ "$(head -c 4 "$out" | od -An -c | tr -d ' ')" = '177ELF' ]
}

kdir="$work/kernel-$abi"
moddir="$kdir/lib/modules/$krel"
if [ ! -f "$kdir/.complete" ]; then
    say "unpacking vmlinuz and the CAN modules of $(basename "$deb")"
    rm -rf "$kdir"
    mkdir -p "$kdir"
    wanted=("./boot/vmlinuz-$krel")
    for p in "${VCAN_MODULE_PATHS[@]}"; do
        wanted+=("./lib/modules/$krel/$p")
    done
    dpkg-deb --fsys-tarfile "$deb" | tar -x -C "$kdir" "${wanted[@]}" \
        || die "cannot unpack ${wanted[*]} from $deb"
    # Each module's dependencies (the .modinfo 'depends=' field) must be among VCAN_MODULES.
    for p in "${VCAN_MODULE_PATHS[@]}"; do
        deps="$(tr '\0' '\n' <"$moddir/$p" | sed -n 's/^depends=//p' | head -n 1)"
        for d in ${deps//,/ }; do
            d="${d//_/-}"
            in_list "$d" "${VCAN_MODULES[@]}" \
                || die "module $p depends on $d, which is not in VCAN_MODULES (${VCAN_MODULES[*]})"
        done
    done
    "$busybox" depmod -b "$kdir" "$krel" || die "busybox depmod -b $kdir $krel failed"
    # The uncompressed vmlinux (the kernel has CONFIG_PVH) boots about twice as fast under TCG
    # as the bzImage, which decompresses itself in emulation. Its XZ payload starts at the
    # first XZ stream header.
    if extract_vmlinux "$kdir/boot/vmlinuz-$krel" "$kdir/vmlinux"; then
        say "extracted vmlinux from the bzImage"
    else
        say "could not extract vmlinux from the bzImage; the VM will boot the bzImage"
        rm -f "$kdir/vmlinux"
    fi
    touch "$kdir/.complete"
fi

# --- the test binaries -----------------------------------------------------------------------

declare -a target_names=()
declare -A target_package=()
for pair in "${VCAN_TEST_TARGETS[@]}"; do
    pkg="${pair%%:*}" t="${pair#*:}"
    [ -z "${target_package[$t]:-}" ] || die "test target name $t is listed twice in VCAN_TEST_TARGETS"
    target_package["$t"]="$pkg"
    target_names+=("$t")
done
for f in tests/tests/vcan_*.rs:ratebench-system-tests devices/tests/vcan*.rs:ratebench-devices; do
    pkg="${f##*:}" f="${f%:*}"
    for g in $f; do
        [ -e "$g" ] || continue
        name="$(basename "$g" .rs)"
        in_list "$pkg:$name" "${VCAN_TEST_TARGETS[@]}" \
            || die "$g is not in VCAN_TEST_TARGETS of $0: list $pkg:$name, so that the VM runs it"
    done
done
: >"$work/cargo-build.json"
for pkg in $(printf '%s\n' "${target_package[@]}" | LC_ALL=C sort -u); do
    cargo_args=(test -p "$pkg" --no-run --message-format=json --profile "$VM_CARGO_PROFILE")
    for t in "${target_names[@]}"; do
        [ "${target_package[$t]}" = "$pkg" ] && cargo_args+=(--test "$t")
    done
    say "cargo ${cargo_args[*]}"
    cargo "${cargo_args[@]}" >>"$work/cargo-build.json" || die "cargo ${cargo_args[*]} failed"
done
declare -A exe=()
while IFS=$'\t' read -r name path; do
    exe["$name"]="$path"
done < <(grep '"reason":"compiler-artifact"' "$work/cargo-build.json" \
    | grep '"kind":\["test"\]' \
    | sed -n 's/.*"target":{[^}]*"name":"\([^"]*\)".*"executable":"\([^"]*\)".*/\1\t\2/p')
for t in "${target_names[@]}"; do
    [ -x "${exe[$t]:-/nonexistent}" ] \
        || die "cargo built no test executable for target $t (see $work/cargo-build.json)"
done

# --- the initramfs ---------------------------------------------------------------------------

stage="$work/initramfs"
rm -rf "$stage"
mkdir -p "$stage"/{bin,usr/bin,tests,proc,sys,dev,tmp,run,lib/modules}

# Copies an executable to $stage/$2 with every library ldd lists (the loader included), at the
# same paths, so that a glibc dynamic binary runs in the VM as on the host.
copy_with_libs() {
    local src="$1" dest="$stage/$2" lib
    install -D -m 0755 "$src" "$dest"
    if ldd "$src" >/dev/null 2>&1; then
        for lib in $(ldd "$src" | grep -o '/[^ ]*'); do
            [ -e "$stage$lib" ] || install -D -m 0755 "$(readlink -f "$lib")" "$stage$lib"
        done
    fi
}
copy_with_libs "$busybox" bin/busybox
copy_with_libs "$(command -v cansend)" usr/bin/cansend
copy_with_libs "$(command -v candump)" usr/bin/candump
for t in "${target_names[@]}"; do
    copy_with_libs "${exe[$t]}" "tests/$t"
done
# The bench profiles and data files the tests read by path (devices/*.toml, *.csv). They are
# staged under /repo-files and copied to the host's absolute path by /init once its file systems
# are mounted (the repository may live under /tmp, which the VM mounts a tmpfs over).
mkdir -p "$stage/repo-files$root/devices"
cp -a "$root"/devices/*.toml "$root"/devices/*.csv "$stage/repo-files$root/devices/"
mkdir -p "$stage/lib/modules/$krel"
cp -a "$moddir/." "$stage/lib/modules/$krel/"
install -m 0755 "$here/init.sh" "$stage/init"
cat >"$stage/vcan.conf" <<EOF
KERNEL_RELEASE='$krel'
MODULES='${VCAN_MODULES[*]}'
IFACE='$VCAN_IFACE'
TESTS='${target_names[*]}'
EOF
initrd="$work/initramfs.cpio.gz"
(cd "$stage" && find . | LC_ALL=C sort | "$busybox" cpio -o -H newc 2>/dev/null) | gzip -1 >"$initrd" \
    || die "building $initrd failed"
say "initramfs $(du -h "$initrd" | cut -f1): busybox, ${VCAN_MODULES[*]}, cansend, candump, ${VCAN_TEST_TARGETS[*]}"

# --- boot ------------------------------------------------------------------------------------

log="$work/vm.log"
boot() {
    local kernel="$1"
    local accel="$VM_ACCEL"
    [ "$accel" != tcg ] || accel="tcg,thread=multi"
    say "booting $(basename "$kernel") under qemu-system-x86_64 -accel $accel (timeout ${VM_TIMEOUT}s)"
    set +e
    # The log keeps the raw console; the copy shown drops SeaBIOS's terminal escapes (which
    # would clear the screen) and the serial line's carriage returns.
    timeout -k 5 "$VM_TIMEOUT" qemu-system-x86_64 \
        -accel "$accel" -cpu max -m 512M -smp 2 \
        -nographic -no-reboot -nodefaults -serial stdio -net none \
        -kernel "$kernel" -initrd "$initrd" \
        -append "console=ttyS0 panic=-1 quiet" </dev/null 2>&1 \
        | tee "$log" | sed -u -e 's/\x1b\[[0-9;?]*[A-Za-z]//g' -e 's/\x1bc//g' -e 's/\r$//'
    local rc="${PIPESTATUS[0]}"
    set -e
    return "$rc"
}
if [ "$VM_ACCEL" != tcg ]; then
    boot_accel_note="; -accel $VM_ACCEL"
else
    boot_accel_note=""
fi
qemu_rc=0
if [ -f "$kdir/vmlinux" ]; then
    boot "$kdir/vmlinux" || qemu_rc=$?
    if grep -q 'PVH ELF Note' "$log"; then
        say "QEMU cannot boot this vmlinux (no PVH entry); booting the bzImage"
        qemu_rc=0
        boot "$kdir/boot/vmlinuz-$krel" || qemu_rc=$?
    fi
else
    boot "$kdir/boot/vmlinuz-$krel" || qemu_rc=$?
fi

result="$(tr -d '\r' <"$log" | sed -n 's/^RATEBENCH-VCAN-RESULT exit=\([0-9][0-9]*\)$/\1/p' | tail -n 1)"
if [ -z "$result" ]; then
    if [ "$qemu_rc" -eq 124 ]; then
        die "the VM printed no result line within ${VM_TIMEOUT}s (timed out${boot_accel_note}); its output is in $log"
    fi
    die "the VM printed no result line (qemu exit status $qemu_rc${boot_accel_note}); its output is in $log"
fi
if [ "$result" -eq 0 ]; then
    say "vcan tests passed in the VM (${VCAN_TEST_TARGETS[*]})"
elif [ "$result" -eq 125 ]; then
    say "the VM could not be set up (modules or $VCAN_IFACE); see the output above"
else
    say "vcan tests FAILED in the VM: exit status $result"
fi
exit "$result"
