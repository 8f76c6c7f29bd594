"""Tar member names of a records shard: the one parser and the one set of safety rules, for reader and validate.

A shard's members are grouped into samples as WebDataset groups them: the name is split by ``base_plus_ext``
(``webdataset.tariterators``, the regular expression ``^((?:.*/|)[^.]+)[.]([^/]*)$``) into the sample key (up to the
first dot of the basename; dots in folder names are kept in the key) and the suffix (the rest: ``<field>.<ext>``),
and consecutive members with the same key form one sample. :class:`~dynarend_data.records.reader.RecordsDataset`
refuses a shard with any problem below, and ``dynarend validate`` reports each as an error, so a shard that
validates is a shard that the reader reads:

* an unsafe name: absolute (starting with a slash, a backslash or ``C:``), holding ``..`` anywhere or a backslash;
* a member that is not a regular file (a link, a device, a folder: tar types other than ``0``, NUL, ``7``);
* a name that ``base_plus_ext`` does not split (no extension, or a dot only in a folder name) or whose key has an
  empty basename (``a/.npy``): WebDataset skips such members silently, so data would go missing unseen;
* a pickle-type member (``.pkl``, ``.pickle``, ``.pyd``, ``.pt``, ``.pth``): records never unpickle;
* a sample whose members are not contiguous (its key in two separate runs: WebDataset would read two samples);
* a suffix twice in one sample, compared lowercased as WebDataset compares them (it raises "duplicate file name").

The tar itself is read by one small header parser, :func:`tar_headers` (ustar names with a prefix, PAX ``path`` and
``size`` records, GNU long names; each header's checksum checked, every member's data inside the file), used by the
reader and validate alike: it finds each member's offset without reading its data.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from dynarend_data.records.layout import PICKLE_EXTENSIONS

__all__ = ["REGULAR_TYPES", "MemberGrouper", "base_plus_ext", "member_problem", "tar_headers", "tar_members"]

#: WebDataset's key/suffix split (``webdataset.tariterators.base_plus_ext``, webdataset 1.0).
_BASE_RE = re.compile(r"^((?:.*/|)[^.]+)[.]([^/]*)$")

#: tar type flags of regular files: ``0``, NUL (old tars) and ``7`` (contiguous file).
REGULAR_TYPES = (b"0", b"\0", b"7")
_ZERO_BLOCK = bytes(512)


def base_plus_ext(name: str) -> tuple[str, str] | None:
    """Split a member name into ``(key, suffix)`` as WebDataset does, or None where WebDataset skips the member.

    Args:
        name: the member's path in the tar, e.g. ``"ep__000003.t.rgb.png"`` or ``"a.b/ep__000003.meta.json"``.

    Returns:
        ``("ep__000003", "t.rgb.png")`` / ``("a.b/ep__000003", "meta.json")``; None for ``"ep__000003"`` (no
        extension) or ``"a.b/c"`` (a dot only in the folder).
    """
    m = _BASE_RE.match(name)
    return (m.group(1), m.group(2)) if m else None


def _unsafe_reason(name: str) -> str | None:
    """Why a member name could leave the folder it is extracted into, or None."""
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        return "an absolute path"
    if ".." in name:
        return "'..' in the name"
    if "\\" in name:
        return "a backslash in the name"
    return None


def member_problem(name: str, typeflag: bytes) -> tuple[str, str] | None:
    """Why the reader refuses a tar member, or None when it is a member of a sample.

    Args:
        name: the member's full name (PAX ``path`` and GNU long names applied).
        typeflag: its one-byte tar type flag (``tarfile.TarInfo.type``).

    Returns:
        ``(kind, message)``: kind ``"unsafe"``, ``"type"``, ``"name"`` or ``"pickle"`` and a message that follows
        ``member '<name>': ``; None for a regular member that ``base_plus_ext`` splits.
    """
    reason = _unsafe_reason(name)
    if reason is not None:
        return "unsafe", f"unsafe name ({reason}): refusing a name with '..' or an absolute path"
    if typeflag not in REGULAR_TYPES:
        return "type", f"not a regular file (tar type {typeflag!r}: a link, a device or a folder): refusing it"
    split = base_plus_ext(name)
    if split is None or split[0].endswith("/"):
        return "name", ("expected <key>.<field>.<ext> (WebDataset's base_plus_ext), found no key or no extension: "
                        "WebDataset would skip it")
    ext = split[1].rsplit(".", 1)[-1].lower()
    if ext in PICKLE_EXTENSIONS:
        return "pickle", f"refusing a pickle-type member (.{ext}); records never unpickle"
    return None


@dataclass
class MemberGrouper:
    """Groups a shard's members into samples in tar order, finding what WebDataset would group differently.

    Feed every member that :func:`member_problem` accepts, in tar order, to :meth:`add`.
    """

    _seen: set[str] = field(default_factory=set)
    _key: str | None = None
    _suffixes: set[str] = field(default_factory=set)

    def add(self, name: str) -> tuple[str, str, bool, str | None]:
        """Take the next member: ``(key, suffix, starts a new sample, problem or None)``."""
        split = base_plus_ext(name)
        assert split is not None, "member_problem() accepts only names that base_plus_ext splits"
        key, suffix = split
        problem = None
        new = key != self._key
        if new:
            if key in self._seen:
                problem = (f"sample {key!r}: members not contiguous (its key in two separate runs: WebDataset would "
                           f"read two samples)")
            self._seen.add(key)
            self._key, self._suffixes = key, set()
        if suffix.lower() in self._suffixes:
            problem = f"sample {key!r}: member {suffix!r} appears twice (WebDataset: duplicate file name)"
        self._suffixes.add(suffix.lower())
        return key, suffix, new, problem


# ------------------------------------------------------------------------------------------------ tar headers


def _octal(field: bytes, what: str) -> int:
    """A numeric tar header field: octal text, or base-256 when the high bit of the first byte is set."""
    if field and field[0] & 0x80:
        return int.from_bytes(bytes([field[0] & 0x7F]) + field[1:], "big")
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text, 8) if text else 0
    except ValueError:
        raise ValueError(f"{what}: not an octal number: {text!r}") from None


def _pax(data: bytes) -> dict[str, str]:
    """Parse the records of a PAX extended header (one ``<len> <key>=<value>`` line each)."""
    out: dict[str, str] = {}
    pos = 0
    while pos < len(data) and data[pos] != 0:
        sp = data.index(b" ", pos)
        length = int(data[pos:sp])
        key, _, value = data[sp + 1 : pos + length - 1].partition(b"=")
        out[key.decode("utf-8")] = value.decode("utf-8", "surrogateescape")
        pos += length
    return out


def tar_members(fh: Any) -> Iterator[tuple[str, bytes, int, int]]:
    """Yield ``(name, typeflag, data offset, size)`` of every tar member of an open file, reading headers only."""
    fd = fh.fileno()
    yield from tar_headers(lambda pos, n: os.pread(fd, n, pos), fh.seek(0, 2))


def tar_headers(read: Any, file_size: int) -> Iterator[tuple[str, bytes, int, int]]:
    """Yield ``(name, typeflag, data offset, size)`` of the tar members in ``file_size`` bytes read by ``read``.

    ``read(pos, n)`` returns up to ``n`` bytes at ``pos`` (a file, or a buffer holding one sample's members).
    Handles ustar names with a prefix, PAX extended headers (``path``, ``size``) and GNU long names; checks each
    header's checksum and that every member's data lies inside the file.
    """
    pos = 0
    long_name: str | None = None
    pax: dict[str, str] = {}
    while True:
        block = read(pos, 512)  # one syscall per header of a file; member data is never read here
        if len(block) < 512 or block == _ZERO_BLOCK:
            if 0 < len(block) < 512:
                raise ValueError(f"truncated tar header at byte {pos}")
            return
        chksum = _octal(block[148:156], "checksum")
        if chksum != sum(block) - sum(block[148:156]) + 256:
            raise ValueError(f"bad tar header checksum at byte {pos}")
        name_b = block[0:100].split(b"\0", 1)[0]
        if block[257:262] == b"ustar":
            prefix = block[345:500].split(b"\0", 1)[0]
            if prefix:
                name_b = prefix + b"/" + name_b
        size = _octal(block[124:136], "size")
        typeflag = block[156:157]
        data_off = pos + 512
        if data_off + size > file_size:
            raise ValueError(f"member at byte {pos}: its {size} bytes run past the end of the {file_size}-byte file")
        pos = data_off + size + (-size) % 512
        if typeflag in (b"x", b"g", b"L", b"K"):
            data = read(data_off, size)
            if typeflag == b"x":
                pax = _pax(data)
            elif typeflag == b"L":
                long_name = data.split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            continue  # global headers and GNU long link names are not needed
        name = pax.get("path") or long_name or name_b.decode("utf-8", "surrogateescape")
        if "size" in pax:
            size = int(pax["size"])
            pos = data_off + size + (-size) % 512
            if data_off + size > file_size:
                raise ValueError(f"member {name!r}: its {size} bytes run past the end of the file")
        pax, long_name = {}, None
        yield name, typeflag, data_off, size
