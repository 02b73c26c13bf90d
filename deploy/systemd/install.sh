#!/bin/sh
# Install the agent's systemd unit, its environment file and the field config:
#     sudo deploy/systemd/install.sh
# (ROOT=DIR installs the files under DIR only: no user, no systemctl; used by the tests.)
# flockctl itself must be at /usr/local/bin/flockctl (docs/field.md, "Install").
set -eu
here=$(cd "$(dirname "$0")" && pwd)
root=${ROOT:-}
install -d "$root/etc/systemd/system" "$root/etc/flockctl"
install -m 644 "$here/flockctl-agent.service" "$root/etc/systemd/system/flockctl-agent.service"
# never overwrite what the operator edited
[ -e "$root/etc/flockctl/agent.env" ] || install -m 644 "$here/agent.env.example" "$root/etc/flockctl/agent.env"
[ -e "$root/etc/flockctl/field.toml" ] || install -m 644 "$here/../../configs/field.toml" "$root/etc/flockctl/field.toml"
if [ -z "$root" ]; then
    id -u flockctl >/dev/null 2>&1 || useradd --system --user-group --groups dialout \
        --home-dir /var/lib/flockctl --shell /usr/sbin/nologin flockctl
    systemctl daemon-reload
    systemctl enable flockctl-agent.service
    echo "installed: edit /etc/flockctl/agent.env and /etc/flockctl/field.toml, then"
    echo "  flockctl preflight --config /etc/flockctl/field.toml --mavlink URL --id ID"
    echo "  sudo systemctl start flockctl-agent && journalctl -fu flockctl-agent -o cat"
fi
