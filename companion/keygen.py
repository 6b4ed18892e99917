"""`companion keygen FILE`: a fresh MAVLink 2 signing key for ``--signing-key`` (docs/security.md).

The key is 32 bytes from os.urandom, written as 64 hex characters in a new file of mode 0600; an existing
file is replaced only with ``--force``.  Nothing of the key is printed.
"""

from __future__ import annotations


def cmd_keygen(args) -> int:
    from slungload.io.keyfile import write_key_file

    write_key_file(args.file, force=args.force)
    print(f"companion: wrote a signing key to {args.file} (mode 0600); give the same file to `sitl --signing-key` "
          "and `companion run --signing-key`")
    return 0


def add_parser(sub) -> None:
    k = sub.add_parser("keygen", help="write a fresh MAVLink 2 signing key file (mode 0600)")
    k.add_argument("file", metavar="FILE", help="the key file to create")
    k.add_argument("--force", action="store_true", help="replace FILE if it exists")
    k.set_defaults(func=cmd_keygen)
