"""Reading a text file a user gave us (leader CSVs, datasets, manifests): UTF-8, BOM allowed.

Excel writes a UTF-8 BOM before the header; it is dropped. Every failure raises the
caller's error type with one message naming the file and, for bytes that are not UTF-8,
the line they are on.
"""
from __future__ import annotations

from pathlib import Path


def read_utf8(path: Path, error: type[Exception], *, what: str = "file", unit: str = "line",
              missing: str | None = None) -> str:
    """``path``'s text. ``what`` names the file in messages ("is a folder, not a <what>"),
    ``unit`` the line counter ("line", "row"); ``missing``: the message for a file that does
    not exist (default: the OS reason, as for any other read failure)."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder, not a {what}")
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise error(f"{path}: {missing}" if missing else f"{path}: cannot read: {exc.strerror or exc}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise error(f"{path}: {unit} {line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def read_recorded_text(path: Path, error: type[Exception]) -> tuple[str, str]:
    """(text, sha256 of the bytes) of a recorded ``.csv`` or gzip-compressed ``.csv.gz`` file (by its
    magic bytes, whatever the name); a BOM is dropped; failures raise ``error`` naming the file."""
    import gzip
    import hashlib

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from None
    sha = hashlib.sha256(data).hexdigest()
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise error(f"{path}: corrupt gzip: {exc}") from None
    try:
        return data.decode("utf-8-sig"), sha
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text: {exc}") from None
