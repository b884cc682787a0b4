#!/usr/bin/env bash
# Install companion as a systemd service on Raspberry Pi OS 64-bit / Debian 12 (docs/deploy.md).
#
#   sudo tools/install_pi.sh [--start] [--enable-uart] [--with-mosquitto] [--dry-run]
#
# Layout: code in a venv under /opt/companion, configuration in /etc/companion (never
# overwritten), data (maps, recordings, state) in /var/lib/companion owned by the system user
# "companion", the unit in /etc/systemd/system. Safe to run again to upgrade.
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PREFIX=/opt/companion
CONF_DIR=/etc/companion
DATA_DIR=/var/lib/companion
USER_NAME=companion
START=0 ENABLE_UART=0 WITH_MOSQUITTO=0 DRY_RUN=0

usage() { sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
for arg in "$@"; do
  case "$arg" in
    --start) START=1 ;;
    --enable-uart) ENABLE_UART=1 ;;
    --with-mosquitto) WITH_MOSQUITTO=1 ;;
    --dry-run) DRY_RUN=1 ;;
    -h|--help) usage 0 ;;
    *) echo "install_pi.sh: unknown option $arg" >&2; usage 2 ;;
  esac
done

run() {  # print every step; execute it unless --dry-run
  echo "+ $*"
  if [ "$DRY_RUN" -eq 0 ]; then "$@"; fi
}
say() { echo "== $*"; }

if [ "$DRY_RUN" -eq 0 ] && [ "$(id -u)" -ne 0 ]; then
  echo "install_pi.sh: run as root (sudo)" >&2
  exit 1
fi
[ -f "$SRC/pyproject.toml" ] || { echo "install_pi.sh: $SRC is not a companion checkout" >&2; exit 1; }
arch="$(uname -m)"
if [ "$arch" != aarch64 ]; then
  echo "warning: $arch is not aarch64; Raspberry Pi OS 64-bit is the tested target" >&2
fi
if ! grep -qs 'VERSION_CODENAME=bookworm' /etc/os-release; then
  echo "warning: not Debian 12 (bookworm); packages may be named differently" >&2
fi

say "system packages"
packages=(python3 python3-venv python3-pip ca-certificates)
[ "$WITH_MOSQUITTO" -eq 1 ] && packages+=(mosquitto mosquitto-clients)
run apt-get update -q
run env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${packages[@]}"

say "system user $USER_NAME (groups dialout, video)"
if ! id -u "$USER_NAME" >/dev/null 2>&1; then
  run useradd --system --user-group --home-dir "$DATA_DIR" --no-create-home \
    --shell /usr/sbin/nologin --comment "companion navigation service" "$USER_NAME"
fi
run usermod -a -G dialout,video "$USER_NAME"

say "virtual environment $PREFIX/venv"
run install -d -m 0755 "$PREFIX"
[ -x "$PREFIX/venv/bin/python" ] || run python3 -m venv "$PREFIX/venv"
run "$PREFIX/venv/bin/python" -m pip install -q --upgrade pip
run "$PREFIX/venv/bin/python" -m pip install -q --upgrade "$SRC"
run rm -rf "$PREFIX/docs"
run cp -r "$SRC/docs" "$PREFIX/docs"

say "configuration $CONF_DIR (kept if present)"
run install -d -m 0750 -o root -g "$USER_NAME" "$CONF_DIR"
if [ ! -e "$CONF_DIR/companion.toml" ]; then
  if [ "$DRY_RUN" -eq 0 ]; then
    "$PREFIX/venv/bin/companion" config --print-default >"$CONF_DIR/companion.toml"
  fi
  echo "+ companion config --print-default > $CONF_DIR/companion.toml"
  run chown root:"$USER_NAME" "$CONF_DIR/companion.toml"
  run chmod 0640 "$CONF_DIR/companion.toml"
fi
run "$PREFIX/venv/bin/companion" config --check "$CONF_DIR/companion.toml"

say "data $DATA_DIR"
run install -d -m 0750 -o "$USER_NAME" -g "$USER_NAME" "$DATA_DIR" "$DATA_DIR/recordings"
if [ -d "$SRC/maps" ] && [ ! -e "$DATA_DIR/maps" ]; then
  # the service's working directory is $DATA_DIR: vision.map = "maps/..." resolves here
  run cp -r "$SRC/maps" "$DATA_DIR/maps"
  run chown -R "$USER_NAME:$USER_NAME" "$DATA_DIR/maps"
fi

if [ "$ENABLE_UART" -eq 1 ]; then
  say "UART for the autopilot (serial console off, hardware UART on; takes effect after reboot)"
  if command -v raspi-config >/dev/null 2>&1; then
    run raspi-config nonint do_serial_cons 1
    run raspi-config nonint do_serial_hw 0
  else
    echo "raspi-config not found: set enable_uart=1 in /boot/firmware/config.txt and remove" \
         "console=serial0,... from /boot/firmware/cmdline.txt by hand" >&2
  fi
fi

if [ "$WITH_MOSQUITTO" -eq 1 ]; then
  say "local MQTT broker (the bridge to the ground is a template: docs/fleet.md)"
  if [ ! -e /etc/mosquitto/conf.d/companion.conf ]; then
    run install -m 0644 "$SRC/deploy/mosquitto/vehicle-bridge.conf" \
      /etc/mosquitto/conf.d/companion.conf.example
  fi
fi

say "systemd unit"
run install -m 0644 "$SRC/systemd/companion.service" /etc/systemd/system/companion.service
run systemctl daemon-reload
run systemctl enable companion.service
if [ "$START" -eq 1 ]; then
  run systemctl restart companion.service
fi

say "done: edit $CONF_DIR/companion.toml, then: systemctl restart companion; journalctl -fu companion"
