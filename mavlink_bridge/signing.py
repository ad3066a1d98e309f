"""MAVLink 2 message signing: key files, timestamps, signatures and replay protection.

A signed packet carries a link id, a 48-bit timestamp in 10 us units since 2015-01-01 UTC
(kept at least at the wall clock and strictly increasing) and the first 6 bytes of
``sha256(key + packet)``. :class:`SignatureVerifier` rejects a packet as

- ``bad_signature`` (forged or corrupted) when the signature does not verify;
- ``replayed`` when its timestamp is not newer than the stream's newest and either was
  already accepted, or is not newer than the newest timestamp that has left the stream's
  window of the last ``replay_window`` accepted ones, or is more than 60 s behind the
  newest. Streams are ``(link id, system id, component id)``. ``replay_window=0`` gives
  MAVLink's strict "must increase" rule; the default 256 tolerates reordering while still
  rejecting every exact replay;
- ``stale`` when a new stream starts more than 60 s behind our clock (MAVLink's rule;
  off with ``check_freshness=False`` for ``.tlog`` replay).

Unlike pymavlink's ``check_signature``, a stream's timestamp is trusted only after its
signature verifies (one forged far-future packet cannot make every genuine one look
replayed), and forged and replayed packets are told apart.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import hmac
import logging
import math
import os
import secrets
import stat
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmloc.errors import ConfigError

__all__ = [
    "KEY_LEN",
    "SignatureVerifier",
    "check_key",
    "read_key_file",
    "sign",
    "signing_timestamp",
    "write_key_file",
]

log = logging.getLogger(__name__)

KEY_LEN = 32
_SIGNING_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink's signing epoch
_FRESHNESS_10US = 6_000_000  # 60 s


def signing_timestamp(unix_time_s: float) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01 UTC) of a Unix time."""
    return max(0, int((unix_time_s - _SIGNING_EPOCH_S) * 100_000))


def check_key(key: Any) -> bytes | None:
    """``key`` if it is ``None`` or 32 bytes; else :class:`ConfigError`."""
    if key is None:
        return None
    if not isinstance(key, bytes) or len(key) != KEY_LEN:
        got = f"{len(key)} bytes" if isinstance(key, bytes | bytearray) else type(key).__name__
        raise ConfigError(f"signing key must be bytes of length {KEY_LEN}; got {got}")
    return key


def sign(key: bytes, packet: bytes, *, link_id: int, timestamp: int) -> bytes:
    """``packet`` (header to CRC) with its 13-byte signature appended."""
    packet += bytes((link_id,)) + timestamp.to_bytes(6, "little")
    return packet + hashlib.sha256(key + packet).digest()[:6]


# --------------------------------------------------------------------------- key files


def write_key_file(path: str | os.PathLike[str], *, overwrite: bool = False) -> bytes:
    """Create a random 32-byte signing key, stored as 64 hex characters in a file of mode 0600.

    Written through a private temporary file and an atomic rename, so a reader never
    sees half a key. An existing file is an error unless ``overwrite``. Returns the key.
    """
    target = Path(path)
    if target.exists() and not overwrite:
        raise ConfigError(f"key file {target} already exists; pass overwrite=True (--force) to replace it")
    if not target.parent.is_dir():
        raise ConfigError(f"key file directory {target.parent} does not exist")
    key = secrets.token_bytes(KEY_LEN)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    try:
        os.fchmod(fd, 0o600)  # mkstemp already uses 0600; be explicit
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(key.hex() + "\n")
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return key


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read a key written by :func:`write_key_file` (64 hex characters, whitespace ignored).

    A file readable by group or others is accepted with a warning. Raises
    :class:`ConfigError` naming the file and what is wrong with it.
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ConfigError(f"key file {p} does not exist (create one with `swarmloc keygen {p}`)") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"key file {p} is not a regular file")
    if st.st_size > 4096:
        raise ConfigError(f"key file {p} must hold 64 hex characters; it has {st.st_size} bytes")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"key file {p} cannot be read: {exc.strerror}") from None
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ConfigError(f"key file {p} must hold 64 hex characters; it holds non-ASCII bytes") from None
    if len(text) != 2 * KEY_LEN:
        raise ConfigError(f"key file {p} must hold {2 * KEY_LEN} hex characters; got {len(text)}")
    for i, ch in enumerate(text):
        if ch not in "0123456789abcdefABCDEF":
            raise ConfigError(f"key file {p} must hold hex characters only; got {ch!r} at position {i}")
    if st.st_mode & 0o077:
        log.warning("key file %s is readable by others (mode %o); use chmod 600", p, st.st_mode & 0o777)
    return bytes.fromhex(text)


# --------------------------------------------------------------------------- verification


@dataclass
class _Stream:
    """Replay protection state of one signing stream."""

    newest: int
    floor: int  # every timestamp <= floor was accepted once or is too old
    window: collections.deque[int]
    seen: set[int]


class SignatureVerifier:
    """Checks signatures and replays of received signed packets (module docstring).

    ``keys`` maps a signer id (a UAV id, or -1 for everything not signed by a UAV) to
    its key; :meth:`check` is told which signer a packet claims. Streams are then
    ``(signer, link id, system id, component id)``. A packet that fails under its
    signer's key is tried under ``previous`` (the generation before a rotation, until
    :meth:`retire_previous`), and, within ``attribution_budget`` key trials per second,
    under every other UAV's key, to tell a UAV signing for another (``wrong_uav_key``;
    ``attributed`` counts them by the signing UAV) from a plain forgery.
    """

    def __init__(
        self,
        key: bytes | None = None,
        *,
        keys: dict[int, bytes] | None = None,
        previous: dict[int, bytes] | None = None,
        replay_window: int = 256,
        check_freshness: bool = True,
        clock: Callable[[], float],
        attribution_budget: float = 20_000.0,
    ) -> None:
        if keys is None:
            if key is None:
                raise ConfigError("SignatureVerifier needs key or keys; got neither")
            keys = {-1: key}
        self.replay_window = replay_window
        self.check_freshness = check_freshness
        self._clock = clock
        self._bases = {s: hashlib.sha256(k) for s, k in keys.items()}
        self._previous = {s: hashlib.sha256(k) for s, k in (previous or {}).items() if keys.get(s) != k}
        self._streams: dict[tuple[int, int, int, int], _Stream] = {}
        self.attribution_budget = attribution_budget
        self._tokens = attribution_budget
        self._tokens_t = clock()
        self.attributed: dict[int, int] = {}
        self.previous_accepted = 0

        self._previous_until = math.inf

    @property
    def has_previous(self) -> bool:
        return bool(self._previous)

    def retire_previous(self) -> None:
        self._previous = {}

    def rotate(self, keys: dict[int, bytes], *, previous_for_s: float) -> int:
        """Verify under ``keys`` from now on, and under the current ones (those that
        changed) until a packet verifies under a changed new key, or ``previous_for_s``
        seconds. Replay-protection streams carry over. Returns how many keys changed."""
        old = {s: b for s, b in self._bases.items()}
        self._bases = {s: hashlib.sha256(k) for s, k in keys.items()}
        self._previous = {s: b for s, b in old.items() if s not in keys or b.digest() != self._bases[s].digest()}
        self._previous_until = self._clock() + previous_for_s
        return len(self._previous)

    def _verifies(self, base: Any, packet: bytes) -> bool:
        h = base.copy()
        h.update(packet[:-6])
        return hmac.compare_digest(h.digest()[:6], packet[-6:])

    def _attribute(self, packet: bytes, signer: int) -> int | None:
        """The UAV whose key signed ``packet`` (which claims ``signer``), within the budget."""
        now = self._clock()
        self._tokens = min(self.attribution_budget, self._tokens + (now - self._tokens_t) * self.attribution_budget)
        self._tokens_t = now
        if self._tokens < len(self._bases):
            return None
        self._tokens -= len(self._bases)
        for other, base in self._bases.items():
            if other != signer and other >= 0 and self._verifies(base, packet):
                return other
        return None

    def check(self, packet: bytes, sysid: int, compid: int, signer: int = -1) -> str | None:
        """``None`` if the signed ``packet`` is acceptable, else the rejection counter's name."""
        base = self._bases.get(signer)
        if base is None:
            return "no_key"
        if self._previous and self._clock() > self._previous_until:
            self._previous = {}
        h = base.copy()  # inline: this runs for every packet
        h.update(packet[:-6])
        if not hmac.compare_digest(h.digest()[:6], packet[-6:]):
            old = self._previous.get(signer)
            if old is not None and self._verifies(old, packet):
                self.previous_accepted += 1
            else:
                if signer >= 0:
                    who = self._attribute(packet, signer)
                    if who is not None:
                        self.attributed[who] = self.attributed.get(who, 0) + 1
                        return "wrong_uav_key"
                return "bad_signature"
        elif self._previous and signer in self._previous:
            self._previous = {}  # the sender has switched to the new generation
        ts = int.from_bytes(packet[-12:-6], "little")
        key = (signer, packet[-13], sysid, compid)
        st = self._streams.get(key)
        if st is None:
            if self.check_freshness and ts + _FRESHNESS_10US < signing_timestamp(self._clock()):
                return "stale"
            st = self._streams[key] = _Stream(newest=ts, floor=-1, window=collections.deque(), seen=set())
        elif ts <= st.newest:
            if (
                self.replay_window == 0
                or ts <= st.floor
                or ts in st.seen
                or ts + _FRESHNESS_10US < st.newest
            ):
                return "replayed"
        if ts > st.newest:
            st.newest = ts
        if self.replay_window == 0:
            st.floor = ts
        else:
            st.window.append(ts)
            st.seen.add(ts)
            if len(st.window) > self.replay_window:
                old_ts = st.window.popleft()
                st.seen.discard(old_ts)
                if old_ts > st.floor:
                    st.floor = old_ts
        return None
