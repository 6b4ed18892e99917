"""Signing key files and their command-line arguments (docs/security.md); the standard library only, so a
program's parser can add the arguments without loading pymavlink.

``--signing-key FILE`` holds the 32-byte secret as 64 hex characters (a trailing newline allowed;
`write_key_file`, behind ``companion keygen FILE``, writes one from os.urandom).
``--signing-passphrase-file FILE`` holds one line of text whose SHA-256 is the key, as MAVProxy's
``signing setup`` derives it from its passphrase.  Either file must give no access to group or others (mode
0600, or 0400), else it is refused with a line naming the file and its mode.  Errors name the file, never
its content.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import stat
from pathlib import Path

from slungload.errors import ConfigError

__all__ = ["KEY_BYTES", "add_arguments", "key_from_arguments", "read_key_file", "read_passphrase_file",
           "write_key_file"]

KEY_BYTES = 32


def _private_bytes(path, what: str) -> bytes:
    """The content of `path`, refused unless only its owner may access it."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(what, f"{p} is not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise ConfigError(what, f"{p} has mode {mode:04o}: a signing secret must be private to its owner "
                              f"(chmod 600 {p})")
        return p.read_bytes()
    except OSError as exc:
        raise ConfigError(what, f"cannot read {p}: {exc.strerror or exc}") from None


def read_key_file(path, what: str = "--signing-key") -> bytes:
    """The 32-byte key of a key file (64 hex characters, a trailing newline allowed)."""
    text = _private_bytes(path, what).strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise ConfigError(what, f"{path} must hold {2 * KEY_BYTES} hex characters (a {KEY_BYTES}-byte key; "
                          "`companion keygen FILE` writes one)")
    return key


def read_passphrase_file(path, what: str = "--signing-passphrase-file") -> bytes:
    """The key of a passphrase file: SHA-256 of its one line (UTF-8, the line end dropped), as MAVProxy."""
    data = _private_bytes(path, what)
    lines = data.decode("utf-8", "replace").splitlines()
    if not lines or not lines[0] or len(lines) > 1:
        raise ConfigError(what, f"{path} must hold one non-empty line, the passphrase")
    return hashlib.sha256(lines[0].encode("utf-8")).digest()


def write_key_file(path, force: bool = False) -> None:
    """A fresh key (os.urandom) in `path` as 64 hex characters, mode 0600; an existing file only with `force`."""
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise ConfigError("keygen", f"{p} exists; --force replaces it") from None
    except OSError as exc:
        raise ConfigError("keygen", f"cannot write {p}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "w") as f:
        os.fchmod(fd, 0o600)  # an existing file replaced with --force keeps its mode otherwise
        f.write(os.urandom(KEY_BYTES).hex() + "\n")


def add_arguments(parser: argparse.ArgumentParser, who: str) -> None:
    """``--signing-key FILE`` and ``--signing-passphrase-file FILE`` (exclusive)."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--signing-key", metavar="FILE", help=f"MAVLink 2 signing: {who} signs every frame it sends and "
                   "refuses unsigned or wrongly signed ones; FILE holds the 32-byte key as 64 hex characters, mode "
                   "0600 (`companion keygen FILE`); docs/security.md")
    g.add_argument("--signing-passphrase-file", metavar="FILE", help="as --signing-key, the key being the SHA-256 "
                   "of the passphrase on FILE's one line (as MAVProxy's `signing setup`); mode 0600")


def key_from_arguments(args) -> bytes | None:
    """The key the arguments name, or None (no signing)."""
    if getattr(args, "signing_key", None):
        return read_key_file(args.signing_key)
    if getattr(args, "signing_passphrase_file", None):
        return read_passphrase_file(args.signing_passphrase_file)
    return None
