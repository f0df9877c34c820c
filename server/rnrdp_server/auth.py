"""API keys: the keys file, who a presented key belongs to, and the refusals.

The file (``rnrdp-serve --api-keys FILE``, or ``RNRDP_API_KEYS_FILE``) holds one
``NAME:KEY`` a line; blank lines and lines starting with ``#`` are skipped.  ``NAME``
(``[A-Za-z0-9_.-]``, at most 64 chars) is who owns the sessions made with ``KEY``; ``KEY``
is everything after the first colon: printable ASCII, no whitespace.  Every name and every key
appears once.  The server re-reads the file on SIGHUP (:meth:`KeyRing.reload`); a file
that no longer parses leaves the keys in use unchanged.

A key is never logged, echoed in an error, or kept in plain text longer than the parse:
the ring holds SHA-256 digests and compares a presented key against every one of them with
:func:`hmac.compare_digest`, so the time taken does not depend on how much of a key was
right, nor on which key matched.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
from typing import Any

from rnrdp_client import wire
from rnrdp_client.protocol import ATTACHMENT_KEY, MAX_ATTACHMENT_BYTES, valid_name
from rnrdp_server.config import SpecError
from rnrdp_server.errors import ApiError

log = logging.getLogger("rnrdp_server.auth")

ENV_VAR = "RNRDP_API_KEYS_FILE"


class KeysFileError(SpecError):
    """A keys file that cannot be used; the message names the file and line, never a key."""


def _digest(key: str | bytes) -> bytes:
    return hashlib.sha256(key.encode() if isinstance(key, str) else key).digest()


def parse_keys(text: str, source: str) -> tuple[tuple[bytes, str], ...]:
    """``(digest, name)`` per key of a keys file's ``text``; KeysFileError naming
    ``source`` and the line for anything malformed."""
    out: list[tuple[bytes, str]] = []
    names: set[str] = set()
    digests: set[bytes] = set()
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, key = line.partition(":")
        where = f"{source}, line {n}"
        if not sep:
            raise KeysFileError(f"{where}: expected NAME:KEY (no colon found)")
        name = name.strip()
        if not valid_name(name):
            raise KeysFileError(f"{where}: key name {name[:64]!r} must match [A-Za-z0-9_.-]{{1,64}}")
        if not key:
            raise KeysFileError(f"{where}: key {name!r} is empty")
        if any(c.isspace() for c in key):
            raise KeysFileError(f"{where}: key {name!r} has whitespace in it")
        if not (key.isascii() and key.isprintable()):  # it travels in an HTTP header
            raise KeysFileError(f"{where}: key {name!r} has characters outside printable ASCII")
        if name in names:
            raise KeysFileError(f"{where}: key name {name!r} appears twice")
        d = _digest(key)
        if d in digests:
            raise KeysFileError(f"{where}: key {name!r} is the same key as an earlier line's")
        names.add(name)
        digests.add(d)
        out.append((d, name))
    if not out:
        raise KeysFileError(f"{source}: holds no NAME:KEY line (it would refuse every client)")
    return tuple(out)


def read_keys(path: str) -> tuple[tuple[bytes, str], ...]:
    try:
        text = open(path, encoding="utf-8").read()
    except FileNotFoundError:
        raise KeysFileError(f"--api-keys {path}: no such file") from None
    except UnicodeDecodeError:
        raise KeysFileError(f"--api-keys {path}: not UTF-8 text") from None
    except OSError as e:
        raise KeysFileError(f"--api-keys {path}: cannot read it: {e.strerror or e}") from None
    return parse_keys(text, f"--api-keys {path}")


class KeyRing:
    """The server's API keys; empty (``path=None``) means an open server."""

    def __init__(self, path: str | None = None):
        self.path = path
        # Replaced whole, never mutated: a request sees the old ring or the new one.  No
        # lock: reloads run in the SIGHUP handler, on the main thread, one after another
        # (a lock would deadlock a second SIGHUP arriving during a reload).
        self._keys: tuple[tuple[bytes, str], ...] = ()
        if path is not None:
            self._keys = read_keys(path)
            _warn_if_readable_by_others(path)

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def names(self) -> list[str]:
        return [n for _, n in self._keys]

    def reload(self) -> bool:
        """Re-read the file (SIGHUP); on any problem the keys in use stay and the problem is
        logged.  Whether the new keys are in use."""
        if self.path is None:
            log.warning("SIGHUP: no --api-keys file to re-read; the server stays open")
            return False
        try:
            keys = read_keys(self.path)
        except KeysFileError as e:
            log.error("SIGHUP: %s; keeping the %d key(s) in use", e, len(self._keys))
            return False
        self._keys = keys
        log.info("SIGHUP: re-read %s: %d key(s) (%s)", self.path, len(keys), ", ".join(n for _, n in keys))
        return True

    def identify(self, key: str | bytes | None) -> str | None:
        """The name of ``key``, or ``None``.  Constant time in the key's content: every
        stored digest is compared, with no early exit."""
        if not key:
            return None
        d = _digest(key)
        found = None
        for stored, name in self._keys:
            if hmac.compare_digest(stored, d):
                found = name
        return found

    def owner(self, key: str | bytes | None) -> str | None:
        """Who makes a request presenting ``key``: ``None`` on an open server, else the
        key's name; ApiError 401 ``unauthorized`` for a missing or unknown key."""
        if self.path is None:
            return None
        if not key:
            raise ApiError("unauthorized", "this server needs an API key: send 'Authorization: Bearer KEY' "
                                           "(Zenoh: the query attachment {\"api_key\": KEY})")
        name = self.identify(key)
        if name is None:
            raise ApiError("unauthorized", "the API key is not one this server knows")
        return name


def bearer_token(value: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header value (``None`` if absent or
    another scheme: such a request is then refused as having no key)."""
    if not value:
        return None
    scheme, _, token = value.strip().partition(" ")
    if scheme.lower() != "bearer":
        return None
    return token.strip() or None


def attachment_key(data: bytes | None) -> str | None:
    """The API key of a Zenoh query attachment ``{"api_key": KEY}``; ``None`` when there is
    none.  ApiError 401 for an attachment that is not such a map (it is checked for size
    before it is decoded)."""
    if not data:
        return None
    if len(data) > MAX_ATTACHMENT_BYTES:
        raise ApiError("unauthorized", f"the query attachment has {len(data)} bytes; at most {MAX_ATTACHMENT_BYTES}")
    try:
        m: Any = wire.decode(data)
    except wire.WireError:
        m = None
    key = m.get(ATTACHMENT_KEY) if isinstance(m, dict) else None
    if not isinstance(key, str):
        raise ApiError("unauthorized", f"the query attachment must be the msgpack map {{{ATTACHMENT_KEY!r}: KEY}}")
    return key


def _warn_if_readable_by_others(path: str) -> None:
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("--api-keys %s is readable by other users (mode %o); chmod 600 it", path, stat.S_IMODE(mode))
