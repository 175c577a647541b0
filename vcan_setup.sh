#!/usr/bin/env bash
# Create and bring up virtual SocketCAN interfaces (default vcan0), or remove them with --down.
#
#   sudo ./vcan_setup.sh                 # vcan0 up
#   sudo ./vcan_setup.sh vcan0 vcan1     # both up
#   sudo ./vcan_setup.sh --down vcan1    # vcan1 removed
#
# Idempotent: an interface already up (or already gone) is left as it is. Before touching
# anything it checks that the kernel has CAN and the vcan driver, and that it runs as root, and
# says exactly which is missing.
# Exit status: 0 done, 2 bad arguments, 3 no CAN in the kernel, 4 no vcan module, 5 not root,
# 6 an interface could not be set up.
set -euo pipefail

program="vcan_setup.sh"
usage="usage: $program [--down] [NAME...]   (NAME defaults to vcan0)"

fail() {
  local status=$1
  shift
  echo "$program: $*" >&2
  exit "$status"
}

down=0
names=()
for argument in "$@"; do
  case "$argument" in
    --down) down=1 ;;
    -h | --help) echo "$usage"; exit 0 ;;
    -*) fail 2 "unknown option '$argument'; $usage" ;;
    *)
      # Linux interface names: at most 15 characters, no '/', ':' or white space.
      if ! [[ "$argument" =~ ^[A-Za-z0-9_.-]{1,15}$ ]]; then
        fail 2 "'$argument' is not a valid interface name (1-15 of A-Z a-z 0-9 _ . -)"
      fi
      names+=("$argument")
      ;;
  esac
done
[ ${#names[@]} -gt 0 ] || names=(vcan0)

release="$(uname -r)"

# The kernel's build setting for OPTION: y, m, n (not set), or empty when no config is readable.
kernel_config() {
  local option=$1 line=""
  if [ -r /proc/config.gz ] && command -v zcat >/dev/null 2>&1; then
    line="$(zcat /proc/config.gz | grep -E "^(# )?$option[= ]" || true)"
  elif [ -r "/boot/config-$release" ]; then
    line="$(grep -E "^(# )?$option[= ]" "/boot/config-$release" || true)"
  else
    return 0
  fi
  case "$line" in
    "$option=y") echo y ;;
    "$option=m") echo m ;;
    *) echo n ;;
  esac
}

# True when module NAME is loaded, built in, or installed as a loadable file.
module_present() {
  local name=$1
  [ -d "/sys/module/$name" ] && return 0
  grep -qs "/$name\.ko" "/lib/modules/$release/modules.builtin" && return 0
  if command -v modinfo >/dev/null 2>&1; then
    modinfo -n "$name" >/dev/null 2>&1 && return 0
  fi
  find "/lib/modules/$release" -name "$name.ko*" -print -quit 2>/dev/null | grep -q .
}

describe_config() {
  if [ -r /proc/config.gz ]; then echo "/proc/config.gz"; else echo "/boot/config-$release"; fi
}

# 1. CAN in the kernel (the protocol family; without it CAN sockets fail with errno 97).
can_setting="$(kernel_config CONFIG_CAN)"
if ! [ -d /proc/net/can ] && ! module_present can; then
  if [ "$can_setting" = n ]; then
    fail 3 "this kernel ($release) has no CAN support: CONFIG_CAN is not set in $(describe_config)," \
      "so SocketCAN and vcan cannot exist here. Use a kernel built with CAN (any distribution" \
      "kernel has it), or run the vcan tests in a VM: tools/vcan-vm"
  fi
  if [ "$can_setting" = m ]; then
    fail 3 "this kernel ($release) has no CAN support installed: CAN is built as a module but" \
      "no can module is in /lib/modules/$release (on Ubuntu: apt install" \
      "linux-modules-extra-$release); or run the vcan tests in a VM: tools/vcan-vm"
  fi
  fail 3 "this kernel ($release) has no CAN support: no can module in /sys/module or" \
    "/lib/modules/$release and no /proc/net/can. Use a kernel built with CAN, or run the" \
    "vcan tests in a VM: tools/vcan-vm"
fi

# 2. The virtual CAN driver.
if ! module_present vcan; then
  case "$(kernel_config CONFIG_CAN_VCAN)" in
    n) vcan_setting="CONFIG_CAN_VCAN is not set" ;;
    m) vcan_setting="CONFIG_CAN_VCAN=m but no vcan module file is installed" ;;
    *) vcan_setting="no vcan module is loaded or installed" ;;
  esac
  fail 4 "no vcan module: this kernel ($release) has CAN but not the virtual CAN driver" \
    "($vcan_setting; looked in /sys/module and /lib/modules/$release). Install the kernel's" \
    "extra modules or use a kernel with CONFIG_CAN_VCAN, or run the vcan tests in a VM: tools/vcan-vm"
fi

# 3. Root.
if [ "$(id -u)" != 0 ]; then
  fail 5 "not root: creating network interfaces needs root; run: sudo ./$program ${*:-vcan0}"
fi
command -v ip >/dev/null 2>&1 || fail 6 "the 'ip' command is missing (Debian package iproute2)"

if [ $down = 0 ] && [ ! -d /sys/module/vcan ] && command -v modprobe >/dev/null 2>&1; then
  modprobe vcan 2>/dev/null || true # 'ip link add' loads it too; this only makes it certain
fi

is_vcan() {
  ip -details link show dev "$1" 2>/dev/null | grep -qw vcan
}

for name in "${names[@]}"; do
  if [ $down = 1 ]; then
    if ! ip link show dev "$name" >/dev/null 2>&1; then
      echo "$name: not present"
    elif ! is_vcan "$name"; then
      fail 6 "$name exists but is not a vcan interface; not removing it"
    else
      ip link delete dev "$name" || fail 6 "could not remove $name"
      echo "$name: removed"
    fi
    continue
  fi
  if ip link show dev "$name" >/dev/null 2>&1; then
    is_vcan "$name" || fail 6 "$name exists but is not a vcan interface; choose another name"
  else
    error="$(ip link add dev "$name" type vcan 2>&1)" || {
      case "$error" in
        *"Unknown device type"*) fail 4 "no vcan module: 'ip link add dev $name type vcan' says: $error" ;;
        *) fail 6 "could not create $name: $error" ;;
      esac
    }
  fi
  ip link set up dev "$name" || fail 6 "could not bring $name up"
  echo "$name: up"
done
