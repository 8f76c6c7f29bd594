"""The plugin registry: novel-view generators, depth estimators, feature teachers and language encoders.

Every kind of plugin is a :class:`typing.Protocol` (``augment/generators/base.py``, ``augment/depth/base.py``,
``augment/features/base.py``, ``language/base.py``) and a registry of *factories*: a callable (usually the class)
that takes keyword arguments and returns an object satisfying the protocol. Built-ins are listed here as
``"module:attribute"`` strings; third-party plugins are entry points of the groups in :data:`GROUPS`::

    [project.entry-points."dynarend_data.generators"]
    my-gen = "my_package.gen:MyGenerator"

Nothing is imported until a plugin is looked up (nerfstudio's entry-point registry, rosbags' plugin dict), so
``dynarend --help`` and ``dynarend plugins`` import no torch or transformers. A built-in name wins over an entry
point of the same name (the entry point is listed as shadowed). An unknown name raises
:class:`~dynarend_data.errors.PluginNotFoundError` listing the available names; an unknown keyword argument a
:class:`~dynarend_data.errors.ConfigError` listing the accepted ones; a missing optional dependency a
:class:`~dynarend_data.errors.MissingDependencyError` naming the extra to install.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal, cast

from dynarend_data.errors import ConfigError, DynarendError, MissingDependencyError, PluginNotFoundError

if TYPE_CHECKING:
    from dynarend_data.augment.depth.base import DepthEstimator
    from dynarend_data.augment.features.base import FeatureTeacher
    from dynarend_data.augment.generators.base import NovelViewGenerator
    from dynarend_data.language.base import LanguageEncoder

Kind = Literal["generator", "depth", "feature", "language"]

GROUPS: dict[str, str] = {
    "generator": "dynarend_data.generators",
    "depth": "dynarend_data.depth_estimators",
    "feature": "dynarend_data.features",
    "language": "dynarend_data.language_encoders",
}
"""Entry-point group of each kind of plugin."""

KIND_NOUNS: dict[str, str] = {
    "generator": "generator", "depth": "depth estimator", "feature": "feature teacher", "language": "language encoder",
}

BUILTINS: dict[str, dict[str, str]] = {
    "generator": {
        "none": "dynarend_data.augment.generators.basic:NoneGenerator",
        "opencv-inpaint": "dynarend_data.augment.generators.basic:OpenCVInpaintGenerator",
        "diffusers-inpaint": "dynarend_data.augment.generators.diffusers_inpaint:DiffusersInpaintGenerator",
        "see3d": "dynarend_data.augment.generators.see3d:See3DGenerator",
    },
    "depth": {
        "rendered": "dynarend_data.augment.depth.rendered:RenderedDepth",
        "depth-anything-v2": "dynarend_data.augment.depth.depth_anything:DepthAnythingV2",
    },
    "feature": {
        "none": "dynarend_data.augment.features.teachers:NoneTeacher",
        "dinov2": "dynarend_data.augment.features.teachers:Dinov2Teacher",
        "radio": "dynarend_data.augment.features.teachers:RadioTeacher",
    },
    "language": {
        "hashing": "dynarend_data.language.hashing:HashingEncoder",
        "clip": "dynarend_data.language.clip:CLIPEncoder",
    },
}
"""Built-in factories (``"module:attribute"``), imported only when looked up."""


@dataclass(frozen=True)
class PluginInfo:
    """One registered plugin, as ``dynarend plugins`` shows it.

    Attributes:
        kind: ``generator``, ``depth``, ``feature`` or ``language``.
        name: the name it is configured by (``--generator NAME``).
        source: ``built-in``, or the distribution that declares the entry point (``name version``).
        target: ``module:attribute`` of its factory.
        group: the entry-point group (empty for a built-in).
        shadowed: True for an entry point whose name a built-in (or an earlier entry point) already has.
    """

    kind: str
    name: str
    source: str
    target: str
    group: str = ""
    shadowed: bool = False


def _check_kind(kind: str) -> None:
    if kind not in GROUPS:
        raise ConfigError(f"unknown plugin kind {kind!r}; expected one of {', '.join(GROUPS)}")


def _entry_points(kind: str) -> list[metadata.EntryPoint]:
    return list(metadata.entry_points(group=GROUPS[kind]))


def _dist_label(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "entry point"
    return f"{dist.metadata['Name']} {dist.version}"


def list_plugins(kind: str | None = None) -> list[PluginInfo]:
    """Every registered plugin (of ``kind``, or of all kinds), built-ins first; imports nothing."""
    kinds = [kind] if kind is not None else list(GROUPS)
    out: list[PluginInfo] = []
    for k in kinds:
        _check_kind(k)
        seen = set(BUILTINS[k])
        out += [PluginInfo(k, name, "built-in", target) for name, target in BUILTINS[k].items()]
        for ep in sorted(_entry_points(k), key=lambda e: e.name):
            out.append(PluginInfo(k, ep.name, _dist_label(ep), ep.value, GROUPS[k], shadowed=ep.name in seen))
            seen.add(ep.name)
    return out


def available(kind: str) -> list[str]:
    """The names a plugin of ``kind`` can be looked up by (built-ins first, then entry points, sorted)."""
    _check_kind(kind)
    names = list(BUILTINS[kind])
    names += sorted({ep.name for ep in _entry_points(kind)} - set(names))
    return names


def check_name(kind: str, name: str) -> str:
    """Return ``name`` if a plugin of ``kind`` has it, else raise :class:`PluginNotFoundError` (imports nothing)."""
    names = available(kind)
    if name not in names:
        raise PluginNotFoundError(f"unknown {KIND_NOUNS[kind]} {name!r}; available: {', '.join(names)} "
                                  f"(third-party ones register in the entry-point group {GROUPS[kind]!r})")
    return name


def plugin_info(kind: str, name: str) -> PluginInfo:
    """The :class:`PluginInfo` that a lookup of ``name`` uses (a built-in before an entry point of that name)."""
    check_name(kind, name)
    return next(p for p in list_plugins(kind) if p.name == name and not p.shadowed)


def origin(kind: str, name: str) -> str:
    """Where plugin ``name`` comes from, with its version (part of the cache key of its outputs)."""
    from dynarend_data import __version__

    info = plugin_info(kind, name)
    return f"built-in dynarend-data {__version__}" if info.source == "built-in" else f"{info.source} {info.target}"


def parse_plugin_args(items: list[str] | None, what: str = "plugin") -> dict[str, Any]:
    """Parse ``["k=v", ...]`` (``--generator-arg k=v``) into keyword arguments.

    Each value is read as YAML when that gives a number, bool, null, list or mapping (``3`` -> 3, ``true`` ->
    True, ``[1, 2]`` -> a list); anything else stays the string as written. Dashes in keys become underscores.
    """
    import yaml

    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key.isidentifier():
            raise ConfigError(f"{what} argument {item!r}: expected KEY=VALUE (e.g. radius=5)")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
        ok = isinstance(value, (bool, int, float, list, dict)) or (value is None and raw.strip() in ("null", "~"))
        out[key] = value if ok else raw
    return out


def _import_target(target: str, what: str) -> Any:
    module_name, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attr.split(".") if attr else []:
            obj = getattr(obj, part)
    except MissingDependencyError:
        raise
    except (ImportError, AttributeError) as err:
        raise DynarendError(f"{what}: cannot import its factory {target!r}: {type(err).__name__}: {err}") from err
    return obj


def factory(kind: str, name: str) -> Callable[..., Any]:
    """The factory of plugin ``name`` of ``kind`` (imports its module)."""
    check_name(kind, name)
    what = f"{KIND_NOUNS[kind]} {name!r}"
    if name in BUILTINS[kind]:
        target = BUILTINS[kind][name]
    else:
        ep = next(e for e in _entry_points(kind) if e.name == name)
        what += f" (entry point {ep.value!r} of {_dist_label(ep)})"
        target = ep.value
    obj = _import_target(target, what)
    if not callable(obj):
        raise DynarendError(f"{what}: {target!r} is not callable (expected a class or factory function)")
    return cast(Callable[..., Any], obj)


def _check_kwargs(fn: Callable[..., Any], kwargs: dict[str, Any], what: str) -> None:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
        return
    params = sig.parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return
    accepted = [p.name for p in params if p.kind in (inspect.Parameter.KEYWORD_ONLY,
                                                      inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ConfigError(f"{what}: unknown argument{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
                          f"accepted: {', '.join(accepted) or '(none)'}")
    missing = [p.name for p in params if p.default is inspect.Parameter.empty and p.name not in kwargs
               and p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    if missing:
        raise ConfigError(f"{what}: missing required argument{'s' if len(missing) > 1 else ''} "
                          f"{', '.join(missing)} (pass {' '.join(m + '=...' for m in missing)})")


def create(kind: str, name: str, **kwargs: Any) -> Any:
    """Look up plugin ``name`` of ``kind`` and build it with ``kwargs``."""
    fn = factory(kind, name)
    what = f"{KIND_NOUNS[kind]} {name!r}"
    _check_kwargs(fn, kwargs, what)
    try:
        obj = fn(**kwargs)
    except DynarendError:
        raise
    except ImportError as err:  # a third-party plugin without its own dependency check
        raise MissingDependencyError(f"{what}: a dependency is missing: {err}") from err
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{what}: {err}") from err
    if not getattr(obj, "name", None):
        with contextlib.suppress(AttributeError):  # a frozen object without a name keeps none
            obj.name = name
    return obj


def get_generator(name: str, **kwargs: Any) -> NovelViewGenerator:
    """The novel-view generator ``name`` built with ``kwargs`` (e.g. ``get_generator("opencv-inpaint")``)."""
    return cast("NovelViewGenerator", create("generator", name, **kwargs))


def get_depth_estimator(name: str, **kwargs: Any) -> DepthEstimator:
    """The depth estimator ``name`` built with ``kwargs`` (e.g. ``get_depth_estimator("rendered")``)."""
    return cast("DepthEstimator", create("depth", name, **kwargs))


def get_feature_teacher(name: str, **kwargs: Any) -> FeatureTeacher:
    """The feature teacher ``name`` built with ``kwargs`` (e.g. ``get_feature_teacher("dinov2", model=DIR)``)."""
    return cast("FeatureTeacher", create("feature", name, **kwargs))


def get_language_encoder(name: str, **kwargs: Any) -> LanguageEncoder:
    """The language encoder ``name`` built with ``kwargs``: ``hashing`` (no weights) or ``clip`` (``model=``)."""
    return cast("LanguageEncoder", create("language", name, **kwargs))


EXTRA_OF_MODULE: dict[str, str] = {
    "transformers": "transformers",
    "safetensors": "transformers",
    "PIL": "transformers",
    "diffusers": "diffusers",
    "accelerate": "diffusers",
}
"""The package extra that installs each optional module."""


def require(module: str, *, extra: str | None = None, what: str = "") -> ModuleType:
    """Import optional ``module`` or raise :class:`MissingDependencyError` naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        extra = extra or EXTRA_OF_MODULE.get(module.split(".")[0], module.split(".")[0])
        prefix = f"{what} needs" if what else "this needs"
        raise MissingDependencyError(
            f"{prefix} the optional dependency {module.split('.')[0]!r}, which is not installed ({err}); install it "
            f"with: pip install 'dynarend-data[{extra}]'"
        ) from err
