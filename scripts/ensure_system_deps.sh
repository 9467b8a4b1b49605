#!/usr/bin/env bash
# open3d needs the system library libusb-1.0 (Debian/Ubuntu package libusb-1.0-0).
set -u
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
    echo "installing libusb-1.0-0 (needed by open3d)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 \
        && exit 0
fi
echo "warning: libusb-1.0 is missing and could not be installed here; open3d will not import." >&2
echo "         install it with your package manager (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)." >&2
echo "         pcgen's default ray-casting back end (embreex) works without it." >&2
exit 0
