"""What every package shares: geometry, camera models, ring buffers, the device registry, service
plumbing (systemd, signals) and config loading."""
