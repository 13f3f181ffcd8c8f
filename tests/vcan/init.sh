#!/bin/busybox sh
# shellcheck shell=dash
# /init of the vcan test VM (copied into the initramfs by tests/vcan/run.sh; not run on the host).
#
# Mounts what the tests need, loads the CAN modules, creates vcan0, runs each test binary listed
# in /vcan.conf with `--ignored --test-threads=1`, prints one line
#   RATEBENCH-VCAN-RESULT exit=<n>
# (0 when every binary passed; the first failing binary's status otherwise; 125 when the VM could
# not be set up), and powers off. run.sh reads that line from the serial console.

/bin/busybox mkdir -p /proc /sys /dev /tmp /run
/bin/busybox mount -t proc proc /proc
/bin/busybox mount -t sysfs sysfs /sys
/bin/busybox mount -t devtmpfs devtmpfs /dev
/bin/busybox mkdir -p /dev/pts
/bin/busybox mount -t devpts -o ptmxmode=0666 devpts /dev/pts   # the virtual IMU's pty
/bin/busybox mount -t tmpfs tmpfs /tmp
/bin/busybox mount -t tmpfs tmpfs /run
# The repository's data files, at their host paths (staged by run.sh; see there).
/bin/busybox cp -a /repo-files/. /
# The initramfs has no /dev/console of its own: take the console (ttyS0) from devtmpfs.
exec </dev/console >/dev/console 2>&1
/bin/busybox --install -s /bin
export PATH=/bin:/usr/bin HOME=/tmp TMPDIR=/tmp

# MODULES (in load order), KERNEL_RELEASE, IFACE and TESTS (binary names under /tests).
# shellcheck source=/dev/null
. /vcan.conf

finish() {
    echo "RATEBENCH-VCAN-RESULT exit=$1"
    sync
    echo o >/proc/sysrq-trigger
    # Power-off is asynchronous; should it not happen, exiting init panics and, with panic=-1
    # and -no-reboot, QEMU quits.
    sleep 30
    exit "$1"
}

setup_failed() {
    echo "RATEBENCH-VCAN: setup failed: $1"
    finish 125
}

echo "RATEBENCH-VCAN: kernel $(uname -r), modules: $MODULES"
for module in $MODULES; do
    modprobe "$module" || setup_failed "modprobe $module"
done
ip link set up dev lo || setup_failed "ip link set up dev lo"
ip link add dev "$IFACE" type vcan || setup_failed "ip link add dev $IFACE type vcan"
ip link set up "$IFACE" || setup_failed "ip link set up $IFACE"
ip link show "$IFACE"

status=0
for test in $TESTS; do
    echo "RATEBENCH-VCAN: running /tests/$test --ignored --test-threads=1"
    # RATEBENCH_VCAN_EMULATED: real-time tests know the machine is emulated (TCG), slower than
    # real hardware, and hold it to what it can keep (vcan_loop.rs says how).
    RATEBENCH_VCAN_IF="$IFACE" RATEBENCH_REQUIRE_TOOLS=1 RATEBENCH_VCAN_EMULATED=1 \
        "/tests/$test" --ignored --test-threads=1
    rc=$?
    echo "RATEBENCH-VCAN: $test exit=$rc"
    if [ "$rc" -ne 0 ] && [ "$status" -eq 0 ]; then
        status=$rc
    fi
done
finish "$status"
