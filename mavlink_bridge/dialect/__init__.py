"""The swarm_ranging MAVLink dialect: XML and its generated pymavlink module.

``swarm_ranging.xml`` (beside this file) includes pymavlink's ``common.xml`` and adds
eleven messages, ids in the otherwise unused block 61000-61999:

======  =======================  ==========================  ===============
id      name                     direction                   max payload [B]
======  =======================  ==========================  ===============
61000   ``SWARM_POLL``           ground station -> swarm     34
61001   ``SWARM_RANGE_REPORT``   relay -> ground station     253 (24 links; 249 if
                                                             range_base is 0)
61002   ``SWARM_ROUND_END``      relay -> ground station     24
61003   ``SWARM_TRUTH_SIM_ONLY`` relay -> ground station     249 (9 UAVs)
61004   ``SWARM_BARO``           relay -> ground station     247 (40 UAVs)
61005   ``SWARM_NAV_ESTIMATE``   ground station -> swarm     240 (7 UAVs)
61006   ``SWARM_RANGE_COMPACT``  relay -> ground station     254 (49 links)
61007   ``SWARM_CLOCK_TRUTH_     relay -> ground station     245 (17 nodes)
        SIM_ONLY``
61008   ``SWARM_CLOCK_ESTIMATE`` ground station -> swarm     235 (10 nodes)
61009   ``SWARM_RANGE_COMPACT_   relay -> ground station     253 (48 links)
        BASED``
61010   ``SWARM_RANGE_COMPACT_   relay -> ground station     251 (48 links)
        CLOCKED``
======  =======================  ==========================  ===============

Units and quantization are in the XML descriptions; :mod:`mavlink_bridge.messages`
turns the messages into SI-unit dataclasses.

Generation: :func:`load` runs pymavlink's ``mavgen`` (MAVLink 2) on first use and caches
the module as ``<cache>/dialects/swarm_ranging_<key>.py``; ``key`` hashes the XML files and
the pymavlink version, so an edit regenerates by itself. ``<cache>`` is
``$SWARMLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/swarmloc``, else ``~/.cache/swarmloc``
(``$TMPDIR/swarmloc-<uid>`` if unwritable). It is written to a private temporary file and
published with :func:`os.replace` (two first imports at once agree); nothing goes into
site-packages and no environment variable is read or changed. The module is registered
as ``pymavlink.dialects.v20.swarm_ranging``, so ``pickle``, ``mavutil.set_dialect`` and
pymavlink's tools find it: ``python -m mavlink_bridge.dialect mavlogdump.py --dialect
swarm_ranging run.tlog`` runs a tool with it registered (a bare ``mavlogdump.py`` would
try to generate it into site-packages); ``--path`` prints the cached module's path.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import importlib.util
import io
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path
from types import ModuleType

from swarmloc.errors import ProtocolError

__all__ = [
    "CUSTOM_MESSAGES",
    "DIALECT_NAME",
    "MAX_PAYLOAD_LEN",
    "MODULE_NAME",
    "XML_PATH",
    "cache_dir",
    "generated_path",
    "load",
]

log = logging.getLogger(__name__)

DIALECT_NAME = "swarm_ranging"
MODULE_NAME = f"pymavlink.dialects.v20.{DIALECT_NAME}"
XML_PATH = Path(__file__).with_name(f"{DIALECT_NAME}.xml")
#: The custom messages (name -> id); ``load`` checks their payloads fit MAVLink's limit.
CUSTOM_MESSAGES = {
    "SWARM_POLL": 61000,
    "SWARM_RANGE_REPORT": 61001,
    "SWARM_ROUND_END": 61002,
    "SWARM_TRUTH_SIM_ONLY": 61003,
    "SWARM_BARO": 61004,
    "SWARM_NAV_ESTIMATE": 61005,
    "SWARM_RANGE_COMPACT": 61006,
    "SWARM_CLOCK_TRUTH_SIM_ONLY": 61007,
    "SWARM_CLOCK_ESTIMATE": 61008,
    "SWARM_RANGE_COMPACT_BASED": 61009,
    "SWARM_RANGE_COMPACT_CLOCKED": 61010,
}
#: MAVLink's payload limit; mavgen itself does not enforce it.
MAX_PAYLOAD_LEN = 255
# The include chain of common.xml, shipped with pymavlink.
_INCLUDES = ("common.xml", "standard.xml", "minimal.xml")


def cache_dir() -> Path:
    """Directory of swarmloc's caches (``$SWARMLOC_CACHE_DIR``, XDG, or ``~/.cache``)."""
    explicit = os.environ.get("SWARMLOC_CACHE_DIR")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "swarmloc"


def _pymavlink_xml_dir() -> Path:
    spec = importlib.util.find_spec("pymavlink")
    if spec is None or spec.origin is None:
        raise ProtocolError("the pymavlink package is required to build the swarm_ranging dialect")
    return Path(spec.origin).parent / "dialects" / "v20"


def _source_key() -> str:
    """Hash of everything the generated code depends on."""
    h = hashlib.sha256()
    h.update(importlib.metadata.version("pymavlink").encode())
    for path in (XML_PATH, *(_pymavlink_xml_dir() / name for name in _INCLUDES)):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def generated_path() -> Path:
    """Where the generated module for the current XML lives (it may not exist yet)."""
    return cache_dir() / "dialects" / f"{DIALECT_NAME}_{_source_key()}.py"


def _generate(target: Path) -> None:
    """Run mavgen into a private temporary directory, then publish atomically."""
    from pymavlink.generator import mavgen

    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".mavgen-") as tmp:
        work = Path(tmp)
        shutil.copyfile(XML_PATH, work / XML_PATH.name)
        for name in _INCLUDES:
            shutil.copyfile(_pymavlink_xml_dir() / name, work / name)
        out = work / f"{DIALECT_NAME}.py"
        opts = mavgen.Opts(str(out), wire_protocol="2.0", language="Python3", validate=True)
        chatter = io.StringIO()
        # mavgen prints progress and calls exit() on invalid XML.
        try:
            with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
                ok = mavgen.mavgen(opts, [str(work / XML_PATH.name)])
        except SystemExit as exc:
            raise ProtocolError(
                f"mavgen rejected {XML_PATH.name}: {chatter.getvalue().strip()[-2000:]}"
            ) from exc
        if not ok or not out.exists():
            raise ProtocolError(
                f"mavgen failed on {XML_PATH.name}: {chatter.getvalue().strip()[-2000:]}"
            )
        os.replace(out, target)
    log.info("generated the %s dialect into %s", DIALECT_NAME, target)


def _check_sizes(module: ModuleType) -> None:
    for name, msgid in CUSTOM_MESSAGES.items():
        cls = module.mavlink_map.get(msgid)
        if cls is None or cls.msgname != name:
            raise ProtocolError(f"generated dialect lacks message {name} (id {msgid})")
        size = cls.unpacker.size
        if size > MAX_PAYLOAD_LEN:
            raise ProtocolError(
                f"message {name} has a {size}-byte payload; MAVLink allows at most {MAX_PAYLOAD_LEN}"
            )


@functools.cache
def load() -> ModuleType:
    """Return the generated pymavlink module of the swarm_ranging dialect.

    Generates it on first use (see the module docstring), imports it from the cache
    and registers it as ``pymavlink.dialects.v20.swarm_ranging``. Later calls return
    the same module object.

    Returns
    -------
    module
        The mavgen output: ``MAVLink`` (parser/packer class), ``MAVLink_<name>_message``
        classes, ``MAVLINK_MSG_ID_<NAME>`` constants, ``mavlink_map`` and the enums.

    Raises
    ------
    ProtocolError
        If mavgen rejects the XML or a custom payload exceeds 255 bytes.
    """
    existing = sys.modules.get(MODULE_NAME)
    if existing is not None:
        return existing
    path = generated_path()
    if not path.exists():
        try:
            _generate(path)
        except OSError as exc:
            # A read-only home must not stop the ground station: fall back to /tmp.
            fallback = Path(tempfile.gettempdir()) / f"swarmloc-{os.getuid()}" / "dialects" / path.name
            log.warning("cannot write the dialect cache %s (%s); using %s", path.parent, exc, fallback)
            path = fallback
            if not path.exists():
                _generate(path)
    spec = importlib.util.spec_from_file_location(MODULE_NAME, path)
    if spec is None or spec.loader is None:
        raise ProtocolError(f"cannot import the generated dialect at {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    _check_sizes(module)
    sys.modules[MODULE_NAME] = module
    import pymavlink.dialects.v20 as v20

    setattr(v20, DIALECT_NAME, module)
    return module
