"""A key per UAV: the key store, and the key rings that sign and verify with it.

Who signs what (MAVLink 2 signatures, ``sha256(key + packet)[:6]``):

============================  =====================================  ==========================
message                       signed with                            checked by
============================  =====================================  ==========================
``SWARM_RANGE_REPORT``        the key of the UAV in its ``rx`` field  the station
round end, truth, heartbeat   the relay's key                        the station
of the swarm's relay
heartbeat, ``SWARM_POLL``     the station's key                      the swarm
of the station
uplink estimate to UAV ``i``  ``uplink_key(i)``, held by the         UAV ``i``'s companion
(issue 12)                    station and UAV ``i`` only             (:meth:`KeyStore.verify_uplink`)
============================  =====================================  ==========================

**The payload's UAV id is authoritative**, not the header's system/component id: a
report fills the row of the UAV named in its ``rx`` field, so that is the key it must
verify under. The header ids cannot name the UAV anyway (ids go to 65534, system ids
to 255; the swarm's relay sends every UAV's report as system 1). Since the signature
covers the payload, a UAV holding only its own key cannot sign a report naming another
UAV; the station counts such a report ``wrong_uav_key`` when it can tell whose key
signed it (:class:`mavlink_bridge.framing.PacketDecoder`), else ``bad_signature``.

Uplink keys are per UAV, not one station key every UAV holds: MAVLink signatures are
symmetric, so whoever can verify a key can sign with it, and a captured UAV holding a
shared uplink key could steer every other vehicle.

Files (:meth:`KeyStore.write`, ``swarmloc keygen --swarm SCENARIO DIR``), each mode 0600:
``DIR/keys.json`` (the store: everything below, what the station and the simulated
swarm load), ``DIR/station.key``, ``DIR/relay.key``, and per UAV ``DIR/uav-NNNN.key``
(its report key) and ``DIR/uav-NNNN.uplink.key`` — what one UAV's companion is given.

Rotation: write a store of a higher ``generation`` over ``keys.json`` (``swarmloc keygen
--swarm SCENARIO DIR --rotate``; atomic rename). The station looks at the file every
loop turn and loads a newer generation at once, accepting the previous generation's keys
until a packet verifies under a changed key of the new one (the swarm has switched), or
for ``PREVIOUS_KEYS_S`` at most; the swarm looks before every round and signs with the
new keys from the first round boundary 2 s after it saw them (the station's time to
load them first). Neither restarts.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import secrets
import stat
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavlink_bridge.signing import KEY_LEN
from swarmloc.errors import ConfigError

__all__ = [
    "PREVIOUS_KEYS_S",
    "RELAY",
    "STORE_FORMAT",
    "KeyRing",
    "KeyStore",
    "StoreWatcher",
    "verify_signature",
    "write_private",
]

STORE_FORMAT = "swarmloc-keys"
STORE_VERSION = 1
#: Signer id of every message that is not a UAV's range report (relay or station).
RELAY = -1
#: Longest time the previous generation's keys stay valid after a rotation.
PREVIOUS_KEYS_S = 10.0


def write_private(path: str | os.PathLike[str], text: str, *, overwrite: bool) -> None:
    """Write ``text`` to ``path`` with mode 0600 through a temporary file and an atomic rename."""
    target = Path(path)
    if target.exists() and not overwrite:
        raise ConfigError(f"key file {target} already exists; pass overwrite=True (--force) to replace it")
    if not target.parent.is_dir():
        raise ConfigError(f"key file directory {target.parent} does not exist")
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(text)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@dataclass(frozen=True)
class KeyRing:
    """The keys one side signs or verifies with, chosen per packet.

    ``default`` signs/verifies every message that is not a range report, and range
    reports too when ``reports`` is ``None`` (one shared key: the old behaviour).
    With ``reports``, a range report is signed/verified by the key of its ``rx`` UAV;
    a UAV without a key there is refused.
    """

    default: bytes | None
    reports: Mapping[int, bytes] | None = None
    generation: int = 0

    @classmethod
    def shared(cls, key: bytes | None) -> KeyRing | None:
        return None if key is None else cls(default=key)

    @property
    def per_uav(self) -> bool:
        return self.reports is not None

    def key(self, signer: int) -> bytes | None:
        """The key of ``signer`` (a UAV id, or :data:`RELAY`); ``None`` if it has none."""
        if signer == RELAY or self.reports is None:
            return self.default
        return self.reports.get(signer)

    def signers(self) -> Iterable[tuple[int, bytes]]:
        if self.default is not None:
            yield RELAY, self.default
        if self.reports is not None:
            yield from self.reports.items()


def _hex_key(text: Any, where: str) -> bytes:
    if not isinstance(text, str) or len(text) != 2 * KEY_LEN:
        got = f"{len(text)} characters" if isinstance(text, str) else type(text).__name__
        raise ConfigError(f"{where} must be {2 * KEY_LEN} hex characters; got {got}")
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise ConfigError(f"{where} must be hex characters only; got {text[:8]!r}...") from None


@dataclass(frozen=True)
class KeyStore:
    """Every key of one swarm (module docstring). ``uavs`` and ``uplink`` map UAV id → key."""

    generation: int
    station: bytes
    relay: bytes
    uavs: dict[int, bytes]
    uplink: dict[int, bytes] = field(default_factory=dict)

    # ---- the API the station, the swarm and (issue 12) the uplink use

    @property
    def station_key(self) -> bytes:
        """The station's key: its heartbeats and polls."""
        return self.station

    def uav_key(self, uav: int) -> bytes:
        """UAV ``uav``'s report key; :class:`ConfigError` if the store has none."""
        try:
            return self.uavs[uav]
        except KeyError:
            raise ConfigError(f"key store has no key for UAV {uav}; it holds UAVs {self._span()}") from None

    def uplink_key(self, uav: int) -> bytes:
        """The key the station signs UAV ``uav``'s uplink estimates with."""
        try:
            return self.uplink[uav]
        except KeyError:
            raise ConfigError(f"key store has no uplink key for UAV {uav}; it holds UAVs {self._span()}") from None

    def verify_uplink(self, packet: bytes, uav: int) -> bool:
        """Whether a signed MAVLink 2 ``packet`` verifies under UAV ``uav``'s uplink key.

        Only the signature is checked (replay protection is the receiver's decoder's);
        a packet signed with any UAV's report key, or another UAV's uplink key, fails.
        """
        return verify_signature(packet, self.uplink_key(uav))

    def uplink_ring(self, uav: int) -> KeyRing:
        """The ring of UAV ``uav``'s uplink: the station signs with it, the companion's
        :class:`~mavlink_bridge.framing.PacketDecoder` verifies under it (with replay
        protection, which :meth:`verify_uplink` alone does not give)."""
        return KeyRing(default=self.uplink_key(uav), generation=self.generation)

    def _span(self) -> str:
        ids = sorted(self.uavs)
        return f"{ids[0]}..{ids[-1]} ({len(ids)})" if ids else "none"

    # ---- rings

    def station_rings(self) -> tuple[KeyRing, KeyRing]:
        """(sign, verify) for the ground station."""
        return (KeyRing(default=self.station, generation=self.generation),
                KeyRing(default=self.relay, reports=dict(self.uavs), generation=self.generation))

    def swarm_rings(self) -> tuple[KeyRing, KeyRing]:
        """(sign, verify) for the (simulated) swarm's relay, which holds every UAV's key."""
        return (KeyRing(default=self.relay, reports=dict(self.uavs), generation=self.generation),
                KeyRing(default=self.station, generation=self.generation))

    # ---- making, rotating, files

    @classmethod
    def generate(cls, uav_ids: Iterable[int], *, generation: int = 1) -> KeyStore:
        ids = sorted({int(u) for u in uav_ids})
        return cls(
            generation=generation, station=secrets.token_bytes(KEY_LEN), relay=secrets.token_bytes(KEY_LEN),
            uavs={u: secrets.token_bytes(KEY_LEN) for u in ids}, uplink={u: secrets.token_bytes(KEY_LEN) for u in ids},
        )

    def rotated(self) -> KeyStore:
        """A fresh set of every key, one generation up."""
        return KeyStore.generate(self.uavs, generation=self.generation + 1)

    def to_json(self) -> str:
        return json.dumps({
            "format": STORE_FORMAT, "version": STORE_VERSION, "generation": self.generation,
            "station": self.station.hex(), "relay": self.relay.hex(),
            "uavs": {str(u): {"key": k.hex(), "uplink": self.uplink[u].hex()} for u, k in sorted(self.uavs.items())},
        }, indent=1) + "\n"

    def write(self, directory: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the store and one file per key into ``directory`` (created); return ``keys.json``.

        The per-key files are written first and ``keys.json`` last, so a watcher of
        ``keys.json`` never sees a generation whose files are not there yet.
        """
        d = Path(directory)
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"key store directory {d} cannot be created: {exc.strerror or exc}") from None
        store = d / "keys.json"
        if store.exists() and not overwrite:
            raise ConfigError(f"key store {store} already exists; pass --rotate to replace its keys or --force")
        write_private(d / "station.key", self.station.hex() + "\n", overwrite=True)
        write_private(d / "relay.key", self.relay.hex() + "\n", overwrite=True)
        for u, k in self.uavs.items():
            write_private(d / f"uav-{u:04d}.key", k.hex() + "\n", overwrite=True)
            write_private(d / f"uav-{u:04d}.uplink.key", self.uplink[u].hex() + "\n", overwrite=True)
        write_private(store, self.to_json(), overwrite=True)
        return store

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> KeyStore:
        """Read ``keys.json``; :class:`ConfigError` naming the file, the field, what is allowed and what came."""
        p = Path(path)
        try:
            st = p.stat()
        except FileNotFoundError:
            raise ConfigError(
                f"key store {p} does not exist (create one with `swarmloc keygen --swarm SCENARIO DIR`)"
            ) from None
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"key store {p} is not a regular file")
        if st.st_size > 64 << 20:
            raise ConfigError(f"key store {p} must be a swarmloc key store (JSON); it has {st.st_size} bytes")
        try:
            data = json.loads(p.read_bytes())
        except OSError as exc:
            raise ConfigError(f"key store {p} cannot be read: {exc.strerror}") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"key store {p} must be JSON written by `swarmloc keygen --swarm`; {exc}") from None
        if not isinstance(data, dict) or data.get("format") != STORE_FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ConfigError(f"key store {p}: format must be {STORE_FORMAT!r}; got {got!r}")
        if data.get("version") != STORE_VERSION:
            raise ConfigError(f"key store {p}: version must be {STORE_VERSION}; got {data.get('version')!r}")
        gen = data.get("generation")
        if not isinstance(gen, int) or isinstance(gen, bool) or gen < 1:
            raise ConfigError(f"key store {p}: generation must be an int >= 1; got {gen!r}")
        uavs_in = data.get("uavs")
        if not isinstance(uavs_in, dict) or not uavs_in:
            raise ConfigError(f"key store {p}: uavs must be a non-empty table of UAV id → keys; got {uavs_in!r:.40}")
        uavs: dict[int, bytes] = {}
        uplink: dict[int, bytes] = {}
        for text, entry in uavs_in.items():
            if not text.isdigit() or not 0 <= int(text) <= 65534:
                raise ConfigError(f"key store {p}: UAV ids must be ints in [0, 65534]; got {text!r}")
            if not isinstance(entry, dict):
                raise ConfigError(f"key store {p}: uavs.{text} must be a table with key and uplink; got {entry!r:.40}")
            uavs[int(text)] = _hex_key(entry.get("key"), f"key store {p}: uavs.{text}.key")
            uplink[int(text)] = _hex_key(entry.get("uplink"), f"key store {p}: uavs.{text}.uplink")
        if st.st_mode & 0o077:
            import logging

            logging.getLogger(__name__).warning(
                "key store %s is readable by others (mode %o); use chmod 600", p, st.st_mode & 0o777)
        return cls(
            generation=gen, station=_hex_key(data.get("station"), f"key store {p}: station"),
            relay=_hex_key(data.get("relay"), f"key store {p}: relay"), uavs=uavs, uplink=uplink,
        )


class StoreWatcher:
    """Tells when ``keys.json`` was replaced (a rotation): cheap enough to ask every round."""

    def __init__(self, path: str | os.PathLike[str], store: KeyStore) -> None:
        self.path = Path(path)
        self.store = store
        self._stamp = self._stat()

    def _stat(self) -> tuple[int, int, int] | None:
        try:
            st = self.path.stat()
        except OSError:
            return None
        return st.st_ino, st.st_mtime_ns, st.st_size

    def poll(self) -> KeyStore | None:
        """The new store if the file changed to a newer generation; ``None`` if not.

        A file that changed but cannot be used, or is not newer, raises
        :class:`ConfigError` once (the caller keeps its keys and reports it).
        """
        stamp = self._stat()
        if stamp == self._stamp or stamp is None:
            return None
        self._stamp = stamp
        new = KeyStore.load(self.path)
        if new.generation <= self.store.generation:
            raise ConfigError(
                f"key store {self.path}: generation must be > {self.store.generation} for a rotation; "
                f"got {new.generation} (keys unchanged)"
            )
        self.store = new
        return new


def verify_signature(packet: bytes, key: bytes) -> bool:
    """Whether the 13-byte MAVLink 2 signature at the end of ``packet`` verifies under ``key``."""
    if len(packet) < 25 or packet[0] != 0xFD or not packet[2] & 0x01:
        return False
    return hmac.compare_digest(hashlib.sha256(key + packet[:-6]).digest()[:6], packet[-6:])
