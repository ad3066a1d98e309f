"""``swarmloc keygen --swarm SCENARIO DIR``: a key per UAV of a scenario, and rotation."""

from __future__ import annotations

from pathlib import Path

from swarmloc.errors import ConfigError

__all__ = ["keygen_swarm"]


def keygen_swarm(scenario_arg: str, directory: str, *, rotate: bool = False, force: bool = False) -> int:
    """Write (or, with ``rotate``, replace one generation up) the key store of a scenario's swarm."""
    from mavlink_bridge.keystore import KeyStore
    from scenarios.model import load_scenario

    scenario = load_scenario(scenario_arg)
    d = Path(directory)
    store_path = d / "keys.json"
    if rotate:
        if not store_path.is_file():
            raise ConfigError(f"keygen --rotate: {store_path} must be an existing key store; it does not exist")
        old = KeyStore.load(store_path)
        if set(old.uavs) != set(range(scenario.nodes)):
            raise ConfigError(f"keygen --rotate: {store_path} holds {len(old.uavs)} nodes; "
                              f"scenario {scenario.name!r} has {scenario.nodes} (UAVs and beacons)")
        store = old.rotated()
    else:
        store = KeyStore.generate(range(scenario.nodes))  # beacons report like UAVs: a key each
    store.write(d, overwrite=rotate or force)
    print(f"wrote generation {store.generation} of {scenario.nodes} node keys (UAVs and beacons), the station's and the relay's to {d} "
          f"(mode 0600); the station and the swarm take {store_path} (--key-store), "
          f"UAV i's companion DIR/uav-NNNN.key and .uplink.key")
    return 0
