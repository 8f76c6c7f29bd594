"""The base of every on-disk manifest: a frozen pydantic model with a format name and an integer version.

``load`` refuses, with a :class:`~dynarend_data.errors.FormatError` naming the file and the field: a file that is
not JSON, a manifest of another format, a version newer than this package reads (or an unknown one), and any
field that fails validation. ``save`` writes atomically (temporary file + rename).

Whatever an error quotes of its input goes through :func:`bounded_repr`, which cuts before formatting (a 700-byte
YAML alias bomb expands to hundreds of millions of values: its full ``repr`` is never built), and
:func:`read_yaml` refuses a document whose aliases expand past :data:`MAX_YAML_VALUES` values.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from pydantic import BaseModel, ConfigDict
from pydantic import ValidationError as PydanticValidationError

from dynarend_data.errors import FormatError
from dynarend_data.io import atomic_write_text

M = TypeVar("M", bound="Manifest")

#: Most values a YAML document may expand to (aliases counted every time they are used), or a quoted repr may show.
MAX_YAML_VALUES = 1_000_000
#: Most characters an error message quotes of an input value.
MAX_QUOTED_CHARS = 200


def bounded_repr(value: Any, limit: int = MAX_QUOTED_CHARS) -> str:
    """``repr(value)`` cut to ``limit`` characters, built without ever formatting the whole value.

    Containers show their first few items and at most three levels (:mod:`reprlib`), strings and bytes are sliced
    before quoting, so the cost is bounded whatever the value holds (a self-referencing or alias-bomb list, a
    200 MB set, a 10**5-digit int).
    """
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxtuple, r.maxdict, r.maxset, r.maxfrozenset, r.maxdeque, r.maxarray = 3, *([6] * 7)
    r.maxstring = r.maxother = r.maxlong = limit
    try:
        text = r.repr(value)
    except Exception:  # a value whose own __repr__ fails (or an int over Python's digit limit)
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def cut(text: str, limit: int = 300) -> str:
    """``text`` cut to ``limit`` characters (with ``...``): for a lower-level error message quoted in ours."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Frozen(BaseModel):
    """A frozen, strict-fields model (unknown keys are errors, not silently dropped)."""

    model_config = ConfigDict(frozen=True, extra="forbid")


class Manifest(Frozen):
    """A versioned on-disk document. Subclasses set ``FORMAT`` and ``VERSION`` and declare their fields.

    Every manifest serialises with two leading keys, ``format`` (e.g. ``dynarend.episode``) and
    ``format_version`` (an integer, bumped on every incompatible change).
    """

    FORMAT: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    FILENAME: ClassVar[str] = ""

    format: str = ""
    format_version: int = 0

    def model_post_init(self, __context: Any) -> None:
        """Fill ``format`` and ``format_version`` when constructed in code."""
        if not self.format:
            object.__setattr__(self, "format", self.FORMAT)
        if not self.format_version:
            object.__setattr__(self, "format_version", self.VERSION)

    @classmethod
    def from_dict(cls: type[M], data: Any, *, source: str = "<dict>") -> M:
        """Validate a parsed document; errors name ``source`` and the failing field."""
        if not isinstance(data, dict):
            raise FormatError(f"{source}: expected a JSON object ({cls.FORMAT}), found {type(data).__name__}")
        fmt = data.get("format")
        if fmt != cls.FORMAT:
            raise FormatError(f"{source}: field 'format': expected {cls.FORMAT!r}, found {bounded_repr(fmt)}")
        version = data.get("format_version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise FormatError(
                f"{source}: field 'format_version': expected a positive integer, found {bounded_repr(version)}"
            )
        if version > cls.VERSION:
            raise FormatError(
                f"{source}: field 'format_version' is {version}, newer than the {cls.VERSION} this version of "
                f"dynarend-data reads: upgrade dynarend-data to read it"
            )
        if version < cls.VERSION:
            data = cls.migrate(dict(data), version, source=source)
        try:
            return cls.model_validate(data)
        except PydanticValidationError as err:
            raise FormatError(f"{source}: {describe_validation_error(err)}") from err

    @classmethod
    def migrate(cls, data: dict[str, Any], version: int, *, source: str) -> dict[str, Any]:
        """Upgrade an older document to ``VERSION``. The base refuses: override when a version is retired."""
        raise FormatError(
            f"{source}: field 'format_version' is {version}; this version of dynarend-data reads only "
            f"{cls.VERSION} for {cls.FORMAT} and has no migration from {version}"
        )

    @classmethod
    def load(cls: type[M], path: Path) -> M:
        """Read and validate a manifest file."""
        path = Path(path)
        text = read_text(path, f"a {cls.FORMAT} manifest")
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise FormatError(f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
        except RecursionError as err:
            raise FormatError(f"{path}: not valid JSON: nested too deeply") from err
        return cls.from_dict(data, source=str(path))

    @classmethod
    def load_yaml(cls: type[M], path: Path, what: str, *, empty_ok: bool = False) -> M:
        """Read a hand-written YAML (or JSON) document: ``format`` and ``format_version`` may be left out.

        Args:
            path: the file.
            what: what the file should be, for the error message (e.g. ``"a topic map YAML"``).
            empty_ok: an empty file is the model's defaults (else the model's validation error).
        """
        data = read_yaml(path, what)
        if data is None and empty_ok:
            data = {}
        if isinstance(data, dict):
            data = {"format": cls.FORMAT, "format_version": cls.VERSION, **data}
        return cls.from_dict(data, source=str(path))

    def to_json(self) -> str:
        """Serialise to indented JSON with ``format`` and ``format_version`` first."""
        body = self.model_dump(mode="json")
        ordered = {"format": body.pop("format"), "format_version": body.pop("format_version"), **body}
        return json.dumps(ordered, indent=2, sort_keys=False) + "\n"

    def save(self, path: Path) -> Path:
        """Write atomically to ``path`` and return it."""
        path = Path(path)
        atomic_write_text(path, self.to_json())
        return path

    def content_hash(self) -> str:
        """sha256 of the canonical JSON (sorted keys), for config and input hashing."""
        canon = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()


def read_text(path: Path, what: str) -> str:
    """A UTF-8 text file; missing, a folder, unreadable or not UTF-8 is a FormatError naming the file and ``what``."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise FormatError(f"{path}: no such file (expected {what})") from err
    except IsADirectoryError as err:
        raise FormatError(f"{path}: is a folder (expected {what}, a file)") from err
    except UnicodeDecodeError as err:
        raise FormatError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason}; expected {what})") from err
    except OSError as err:
        raise FormatError(f"{path}: cannot read ({err.strerror or type(err).__name__}; expected {what})") from err


def check_expansion(data: Any, source: str, limit: int = MAX_YAML_VALUES) -> None:
    """Refuse parsed YAML that refers to itself or whose aliases expand past ``limit`` values (an alias bomb).

    YAML aliases share one object, so a few hundred bytes can describe a nest of 10**9 values that every later
    walk (validation, hashing, a repr) would expand. Counting takes one visit per distinct container.

    Raises:
        FormatError: naming ``source``, the count reached and the limit.
    """
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(obj: Any) -> int:
        if not isinstance(obj, dict | list):
            return 1
        key = id(obj)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise FormatError(f"{source}: a YAML alias refers to the value that contains it (a recursive document)")
        active.add(key)
        items = [*obj.keys(), *obj.values()] if isinstance(obj, dict) else obj
        total = 1
        for item in items:
            total += size(item)
            if total > limit:
                raise FormatError(f"{source}: the YAML expands to more than {limit} values through its aliases (an "
                                  f"alias bomb?); write the values out or shorten the document")
        active.discard(key)
        sizes[key] = total
        return total

    size(data)


def read_yaml(path: Path, what: str) -> Any:
    """Parse a YAML (or JSON) file; missing, not UTF-8, bad YAML or an alias bomb is a FormatError naming the file."""
    import yaml

    path = Path(path)
    text = read_text(path, what)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise FormatError(f"{path}: not valid YAML: {cut(' '.join(str(err).split()))}") from err
    except RecursionError as err:
        raise FormatError(f"{path}: not valid YAML: nested too deeply") from err
    check_expansion(data, str(path))
    return data


def describe_validation_error(err: PydanticValidationError, limit: int = 3, prefix: str = "") -> str:
    """Turn a pydantic error into 'field a.b.0: expected ..., found ...' parts (at most ``limit``), one line.

    ``prefix`` goes before every field location (``"stages.augment"``). What is quoted of the input is cut to 80
    characters before it is formatted (:func:`bounded_repr`).
    """
    parts = []
    errors = err.errors()
    for e in errors[:limit]:
        loc = ".".join([*([prefix] if prefix else []), *(str(x) for x in e["loc"])])
        msg = " ".join(str(e["msg"]).removeprefix("Value error, ").split())
        if not loc:  # a model-level check: its message names the fields
            parts.append(msg)
            continue
        if e["type"] == "missing":
            parts.append(f"field '{loc}': {msg}")
            continue
        parts.append(f"field '{loc}': {msg} (found {bounded_repr(e.get('input'), 80)})")
    more = len(errors) - limit
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)


def config_hash(obj: BaseModel | dict[str, Any]) -> str:
    """sha256 of a config's canonical JSON: equal configs give equal hashes, across runs and machines."""
    data = obj.model_dump(mode="json") if isinstance(obj, BaseModel) else obj
    canon = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()
