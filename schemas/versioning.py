"""Contract versions: ``name`` + ``MAJOR.MINOR`` written into Parquet key-value metadata and manifests.

Rule: a reader accepts any version whose major it knows (older minors and newer minors both read, a newer
minor only adds optional fields); it refuses a newer major with :class:`SchemaVersionError`.
"""
from __future__ import annotations

from dataclasses import dataclass

from schemas.errors import SchemaVersionError, InputError


@dataclass(frozen=True)
class ContractVersion:
    """A named, versioned contract, e.g. ``ContractVersion("modalink.shard", 1, 0)``."""

    name: str
    major: int
    minor: int

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}"

    def metadata(self) -> dict[bytes, bytes]:
        """Key-value pairs for Parquet/Arrow schema metadata."""
        return {b"modalink.schema": self.name.encode(), b"modalink.schema_version": str(self).encode()}

    def check(self, found: str, where: str) -> tuple[int, int]:
        """Validate a version string read from ``where``; return (major, minor) or raise.

        Raises:
            SchemaVersionError: if ``found`` has a newer major than this reader supports.
            InputError: if ``found`` is not of the form ``MAJOR.MINOR``.
        """
        try:
            major_s, minor_s = str(found).split(".", 1)
            major, minor = int(major_s), int(minor_s)
        except ValueError:
            raise InputError(f"{where}: unreadable {self.name} version {found!r}; the file is not a modalink {self.name} file") from None
        if major > self.major:
            raise SchemaVersionError(
                f"{where}: {self.name} version {found} is newer than this modalink supports ({self}); "
                f"upgrade modalink to read it"
            )
        return major, minor


def read_metadata_version(metadata: dict[bytes, bytes] | None, contract: ContractVersion, where: str) -> tuple[int, int]:
    """Check the contract name and version stored in Arrow metadata against ``contract``."""
    metadata = metadata or {}
    name = metadata.get(b"modalink.schema", b"").decode(errors="replace")  # a damaged name is no contract's
    if name != contract.name:
        raise InputError(f"{where}: not a {contract.name} file (schema {name[:40] or 'missing'}); point at a file "
                         "modalink wrote")
    return contract.check(metadata.get(b"modalink.schema_version", b"").decode(errors="replace"), where)


SEAL_KEY = "content_sha256"


def content_sha256(doc: dict) -> str:
    """SHA-256 of a JSON document's content without its seal: key-sorted, compact, so the same content
    hashes the same whatever the indentation it was written with."""
    import hashlib
    import json

    body = {k: v for k, v in doc.items() if k != SEAL_KEY}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def seal(doc: dict) -> dict:
    """``doc`` with ``content_sha256`` set over the rest of it (what :func:`check_seal` verifies)."""
    return {**{k: v for k, v in doc.items() if k != SEAL_KEY}, SEAL_KEY: content_sha256(doc)}


def check_seal(doc: dict, where: str, remedy: str) -> None:
    """Refuse a manifest whose content no longer matches its seal: a hand edit (a changed georef, view list or
    hash) would otherwise be used silently, since the manifest's own hashes cover its data files, not itself.

    Raises:
        InputError: the seal is missing or differs; names ``where`` and ``remedy``.
    """
    found = doc.get(SEAL_KEY)
    if not isinstance(found, str):
        raise InputError(f"{where}: has no {SEAL_KEY} (edited, or written by another tool); {remedy}")
    if found != content_sha256(doc):
        raise InputError(f"{where}: its content does not match its {SEAL_KEY} (the file was edited after it was "
                         f"written); {remedy}")
