"""The application above the protocol: swarm node → (MAVLink/UDP) → station; the runner and CLI drive both (docs/architecture.md)."""
