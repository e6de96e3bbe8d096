"""API tokens: each belongs to one tenant; only a SHA-256 of it is stored.

Tokens live in ``DATA_DIR/auth/tokens.json`` (durable, shared by every API replica), written atomically
under a file lock. A token is ``tgvo_`` + 32 random URL-safe bytes, so a plain hash (no slow KDF) is enough:
guessing is hopeless and the file alone never lets anyone in.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import re
import secrets
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from model.atomic import atomic_write_text
from model.errors import InputError

TOKEN_PREFIX = "tgvo_"
TENANT_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")


@dataclass(frozen=True)
class TokenEntry:
    """A stored token: its id (for humans), tenant, hash and creation time (epoch seconds)."""

    token_id: str
    tenant: str
    sha256: str
    created_at: float


def hash_token(token: str) -> str:
    """Hex SHA-256 of a token (what is stored)."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def check_tenant_name(tenant: str) -> str:
    """Return ``tenant`` if it is a valid name (letters, digits, ``_.-``, at most 63), else InputError."""
    if not TENANT_PATTERN.match(tenant or ""):
        raise InputError(f"invalid tenant name {tenant!r}: use 1-63 letters, digits, '_', '.', '-'",
                         code="invalid_tenant")
    return tenant


class TokenStore:
    """The durable token table of one data dir. Reads are cached by file modification time."""

    def __init__(self, data_dir: Path) -> None:
        self.path = Path(data_dir) / "auth" / "tokens.json"
        self._cache_key: tuple[int, int] | None = None
        self._by_hash: dict[str, TokenEntry] = {}

    @contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_suffix(".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def _read(self) -> list[TokenEntry]:
        if not self.path.exists():
            return []
        data = json.loads(self.path.read_text(encoding="utf-8"))
        return [TokenEntry(**row) for row in data.get("tokens", [])]

    def create(self, tenant: str) -> tuple[str, TokenEntry]:
        """Make a new token for ``tenant``; returns (the token — shown once, never stored — and its entry)."""
        check_tenant_name(tenant)
        token = TOKEN_PREFIX + secrets.token_urlsafe(32)
        entry = TokenEntry(token_id=secrets.token_hex(6), tenant=tenant, sha256=hash_token(token),
                           created_at=time.time())
        with self._locked():
            entries = self._read() + [entry]
            atomic_write_text(self.path, json.dumps({"tokens": [e.__dict__ for e in entries]}, indent=1))
        return token, entry

    def revoke(self, token_id: str) -> bool:
        """Delete the token with this id; True when one was removed."""
        with self._locked():
            entries = self._read()
            kept = [e for e in entries if e.token_id != token_id]
            if len(kept) != len(entries):
                atomic_write_text(self.path, json.dumps({"tokens": [e.__dict__ for e in kept]}, indent=1))
        return len(kept) != len(entries)

    def list(self) -> list[TokenEntry]:
        """Every stored token entry (hashes only)."""
        return self._read()

    def tenant_for(self, token: str) -> str | None:
        """The tenant a token belongs to, or None when it is unknown."""
        try:
            stat = self.path.stat()
        except FileNotFoundError:
            return None
        key = (stat.st_mtime_ns, stat.st_size)
        if key != self._cache_key:
            self._by_hash = {e.sha256: e for e in self._read()}
            self._cache_key = key
        entry = self._by_hash.get(hash_token(token))
        return entry.tenant if entry is not None else None
