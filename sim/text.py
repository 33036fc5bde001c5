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
