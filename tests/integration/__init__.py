"""Integration tests: real Zenoh sessions on loopback."""
