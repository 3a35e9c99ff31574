#!/usr/bin/env bash
# Set up a kinefuse board: a dedicated user, device groups, udev rules, the program, the
# configuration, the systemd unit; then enable and start the service.
#
#   sudo systemd/install.sh [--prefix /opt/kinefuse] [--config FILE] [--no-start] [--dry-run]
#
# Run it from a checkout (or an unpacked source tree) on the board. It is idempotent: run it
# again after an update. An existing /etc/kinefuse/kinefuse.toml is never overwritten; the new
# example is put beside it as kinefuse.toml.example. --dry-run prints every command instead of
# running it (no root needed).
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PREFIX=/opt/kinefuse
CONFIG_SRC="$SRC/systemd/kinefuse.example.toml"
START=1
DRY=0
USER_NAME=kinefuse
ETC=/etc/kinefuse
UNIT_DIR=/etc/systemd/system
RULES_DIR=/etc/udev/rules.d

usage() { sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) PREFIX="$2"; shift 2 ;;
    --config) CONFIG_SRC="$2"; shift 2 ;;
    --no-start) START=0; shift ;;
    --dry-run) DRY=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

run() {
  if [ "$DRY" = 1 ]; then printf '+ %s\n' "$*"; else "$@"; fi
}
say() { printf '== %s\n' "$*"; }

if [ "$DRY" = 0 ] && [ "$(id -u)" != 0 ]; then
  echo "install.sh: run as root (sudo), or with --dry-run to see what it would do" >&2
  exit 1
fi
for f in "$SRC/pyproject.toml" "$SRC/systemd/kinefuse.service" "$CONFIG_SRC"; do
  [ -f "$f" ] || { echo "install.sh: missing $f (run from a kinefuse source tree)" >&2; exit 1; }
done
command -v python3 >/dev/null || { echo "install.sh: python3 (>= 3.11) is needed" >&2; exit 1; }

say "groups and user"
for g in dialout i2c video; do
  getent group "$g" >/dev/null || run groupadd --system "$g"
done
if ! id "$USER_NAME" >/dev/null 2>&1; then
  run useradd --system --user-group --no-create-home --home-dir /var/lib/kinefuse \
      --shell /usr/sbin/nologin --comment "kinefuse service" "$USER_NAME"
fi
# The unit adds these with SupplementaryGroups=; membership also lets an operator run
# 'sudo -u kinefuse kinefuse doctor' with the same rights as the service.
run usermod --append --groups dialout,i2c,video "$USER_NAME"

say "program into $PREFIX"
run install -d -m 0755 "$PREFIX"
[ -x "$PREFIX/venv/bin/python" ] || run python3 -m venv "$PREFIX/venv"
run "$PREFIX/venv/bin/python" -m pip install --quiet --upgrade "$SRC"
run install -m 0644 "$SRC/README.md" "$PREFIX/README.md"

say "udev rules"
if [ -f "$SRC/systemd/99-kinefuse.rules" ]; then
  run install -m 0644 "$SRC/systemd/99-kinefuse.rules" "$RULES_DIR/99-kinefuse.rules"
  run udevadm control --reload-rules
  run udevadm trigger --subsystem-match=tty --subsystem-match=i2c-dev \
      --subsystem-match=video4linux
else
  echo "warning: $SRC/systemd/99-kinefuse.rules not found; devices keep their default names" >&2
fi

say "configuration in $ETC"
run install -d -m 0755 "$ETC"
if [ -f "$ETC/kinefuse.toml" ]; then
  run install -m 0644 "$CONFIG_SRC" "$ETC/kinefuse.toml.example"
  echo "kept the existing $ETC/kinefuse.toml (new example: $ETC/kinefuse.toml.example)"
else
  run install -m 0644 "$CONFIG_SRC" "$ETC/kinefuse.toml"
fi
# Refuse to enable a service whose config would not load: the error names the bad key.
run "$PREFIX/venv/bin/kinefuse" config check --quiet "$ETC/kinefuse.toml"

say "systemd unit"
if [ "$PREFIX" = /opt/kinefuse ]; then
  run install -m 0644 "$SRC/systemd/kinefuse.service" "$UNIT_DIR/kinefuse.service"
else
  run sh -c "sed 's#/opt/kinefuse#$PREFIX#g' '$SRC/systemd/kinefuse.service' \
      > '$UNIT_DIR/kinefuse.service'"
fi
run systemctl daemon-reload
if [ "$START" = 1 ]; then
  run systemctl enable --now kinefuse.service
  run systemctl --no-pager --lines=5 status kinefuse.service || true
else
  run systemctl enable kinefuse.service
fi
say "done: 'journalctl -u kinefuse -f' to follow, 'kinefuse status' for the live state"
