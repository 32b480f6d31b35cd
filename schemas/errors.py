"""The one error family of modalink.

Every message says what was wrong, where (file, topic, time) and what to do. The CLI turns a
``ModalinkError`` into one line on stderr and a non-zero exit; a traceback only with ``--debug``.
"""
from __future__ import annotations


class ModalinkError(Exception):
    """Base of every error modalink raises on purpose. ``exit_code`` is what the CLI returns."""

    exit_code = 1


class InputError(ModalinkError):
    """A drive log, shard or file given by the user is missing, unreadable, corrupt or incomplete."""

    exit_code = 2


class CalibrationError(InputError):
    """Intrinsics or extrinsics are missing, inconsistent or cannot be resolved."""

    exit_code = 3


class SchemaVersionError(ModalinkError):
    """A file was written by a newer, incompatible (major) version of a modalink contract."""

    exit_code = 4


class ConfigError(ModalinkError):
    """A config value, preset name, TOML file or CLI override is invalid."""

    exit_code = 5


class WorkspaceError(ModalinkError):
    """The workspace lacks what a command needs (no shards, no model, no map...)."""

    exit_code = 6
