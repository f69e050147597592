"""Shared runtime: Zenoh sessions, the service base, transport and certificates, the router, config loading."""
