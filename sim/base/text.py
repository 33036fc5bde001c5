"""Reading a text file a user gave us (leader CSVs, datasets, manifests, recorded files): UTF-8, BOM allowed.

Excel writes a UTF-8 BOM before the header; it is dropped. Every failure raises the
caller's error type with one message naming the file and, for bytes that are not UTF-8,
the line they are on.
"""
from __future__ import annotations

import re
from collections.abc import Iterator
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


MAX_LINE_CHARS = 1 << 20  # the longest line a recorded file may have (a CSV row: ~100 characters)
_NOT_UTF8 = re.compile("[\udc80-\udcff]")  # what errors="surrogateescape" makes of a byte that is not UTF-8


def recorded_lines(path: Path, error: type[Exception]) -> tuple[str, Iterator[str]]:
    """(sha256 of the bytes, the text's lines one at a time) of a recorded ``.csv`` or gzip-compressed
    ``.csv.gz`` file (by its magic bytes, whatever the name), read as it is iterated: a large file is
    never held whole. A BOM is dropped; any line end (``\\n``, ``\\r\\n``, ``\\r``) reads as ``\\n``. A file
    that cannot be read, a corrupt gzip stream, bytes that are not UTF-8 and a line longer than
    :data:`MAX_LINE_CHARS` raise ``error`` naming the file (and the line)."""
    import hashlib

    path = Path(path)
    try:
        with path.open("rb") as f:
            sha = hashlib.file_digest(f, "sha256").hexdigest()
            f.seek(0)
            gzipped = f.read(2) == b"\x1f\x8b"
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from None
    return sha, _lines(path, gzipped, error)


def _lines(path: Path, gzipped: bool, error: type[Exception]) -> Iterator[str]:
    import gzip
    import io
    import zlib

    line = 0
    try:
        with path.open("rb") as raw, (gzip.GzipFile(fileobj=raw) if gzipped else raw) as f, \
                io.TextIOWrapper(f, encoding="utf-8-sig", errors="surrogateescape") as text:
            while chunk := text.readline(MAX_LINE_CHARS + 1):
                line += 1
                if len(chunk) > MAX_LINE_CHARS:
                    raise error(f"{path}: line {line}: longer than {MAX_LINE_CHARS} characters (not a CSV file of rows?)")
                if not chunk.isascii() and (bad := _NOT_UTF8.search(chunk)):
                    raise error(f"{path}: line {line}: not UTF-8 text (byte 0x{ord(bad.group()) - 0xdc00:02x} at "
                                f"column {bad.start() + 1})")
                yield chunk
    except (EOFError, zlib.error, OSError) as exc:  # a truncated stream, a corrupt deflate block, a CRC
        # or length check (gzip.BadGzipFile, an OSError), a failing read
        what = "corrupt gzip" if isinstance(exc, (EOFError, zlib.error, gzip.BadGzipFile)) else "cannot read"
        where = f" after line {line}" if line else ""
        raise error(f"{path}: {what}{where}: {getattr(exc, 'strerror', None) or exc}") from None
