"""The base of every on-disk manifest: a frozen pydantic model with a format name and an integer version.

``load`` refuses, with a :class:`~dynarend_data.errors.FormatError` naming the file and the field: a file that is
not JSON, a manifest of another format, a version newer than this package reads (or an unknown one), and any
field that fails validation. ``save`` writes atomically (temporary file + rename).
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
            raise FormatError(f"{source}: field 'format': expected {cls.FORMAT!r}, found {fmt!r}")
        version = data.get("format_version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise FormatError(f"{source}: field 'format_version': expected a positive integer, found {version!r}")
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
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError as err:
            raise FormatError(f"{path}: no such file (expected a {cls.FORMAT} manifest)") from err
        except OSError as err:
            raise FormatError(f"{path}: cannot read: {err}") from err
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise FormatError(f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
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


def read_yaml(path: Path, what: str) -> Any:
    """Parse a YAML (or JSON) file; a missing file or bad YAML is a FormatError naming the file and ``what``."""
    import yaml

    path = Path(path)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise FormatError(f"{path}: no such file (expected {what})") from err
    except yaml.YAMLError as err:
        raise FormatError(f"{path}: not valid YAML: {err}") from err


def describe_validation_error(err: PydanticValidationError, limit: int = 3) -> str:
    """Turn a pydantic error into 'field a.b.0: expected ..., found ...' lines (at most ``limit``)."""
    parts = []
    for e in err.errors()[:limit]:
        loc = ".".join(str(x) for x in e["loc"])
        msg = str(e["msg"]).removeprefix("Value error, ")
        if not loc:  # a model-level check: its message names the fields
            parts.append(msg)
            continue
        found_s = repr(e.get("input"))
        if len(found_s) > 80:
            found_s = found_s[:77] + "..."
        parts.append(f"field '{loc}': {msg} (found {found_s})" if e["type"] != "missing" else f"field '{loc}': {msg}")
    more = len(err.errors()) - limit
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)


def config_hash(obj: BaseModel | dict[str, Any]) -> str:
    """sha256 of a config's canonical JSON: equal configs give equal hashes, across runs and machines."""
    data = obj.model_dump(mode="json") if isinstance(obj, BaseModel) else obj
    canon = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()
