"""Authentication material and role configs for the daemon's Zenoh session (docs/security.md)."""

from anklebot_hil.io.security.credentials import (
    credentials_dir,
    init_credentials,
    load_credential,
    observer_zenoh_config,
    operator_zenoh_config,
    secure_daemon_config,
)

__all__ = [
    "credentials_dir",
    "init_credentials",
    "load_credential",
    "observer_zenoh_config",
    "operator_zenoh_config",
    "secure_daemon_config",
]
