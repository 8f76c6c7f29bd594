"""The plugin registry: built-ins, a real third-party distribution found by its entry points, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dynarend_data.errors import ConfigError, MissingDependencyError, PluginNotFoundError
from dynarend_data.plugins import BUILTINS, GROUPS, get_generator, get_language_encoder, list_plugins, require

DYNAREND = Path(sys.executable).with_name("dynarend")

PLUGIN_SOURCE = '''
"""A throw-away dynarend plugin distribution (installed into a temporary site dir by a test)."""
import numpy as np


class Upper:
    """A language encoder: one token per character code."""

    name = "upper"

    def __init__(self, dim=4, max_tokens=3):
        self.dim, self.max_tokens = dim, max_tokens

    def encode(self, texts):
        import torch

        f = torch.zeros(len(texts), self.max_tokens, self.dim)
        m = torch.zeros(len(texts), self.max_tokens, dtype=torch.bool)
        for b, t in enumerate(texts):
            for i, c in enumerate(t.upper()[: self.max_tokens]):
                f[b, i, :] = ord(c)
                m[b, i] = True
        return f, m


class Paint:
    """A generator that paints the holes one colour."""

    name = "paint"
    device = "cpu"
    batch_size = 8

    def __init__(self, value=7):
        self.value = int(value)

    def config(self):
        return {"value": self.value}

    def generate(self, reference, warped):
        out = warped.rgb.copy()
        out[~warped.mask] = self.value
        return out


class Shadow(Paint):
    """Has the name of a built-in: listed as shadowed, never used."""
'''


def make_site(root: Path, *, entry_points: str, name: str = "throwaway-plugin", version: str = "0.1") -> Path:
    """A site dir holding one installed distribution (its code + a dist-info with real entry-point metadata)."""
    site = root / "site"
    pkg = site / "throwaway_plugin"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(PLUGIN_SOURCE)
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    (info / "RECORD").write_text("")
    (info / "INSTALLER").write_text("test\n")
    return site


ENTRY_POINTS = """\
    [dynarend_data.language_encoders]
    upper = throwaway_plugin:Upper

    [dynarend_data.generators]
    paint = throwaway_plugin:Paint
    none = throwaway_plugin:Shadow
"""


def _env(site: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_builtins_listed_without_imports():
    code = ("import sys; from dynarend_data.plugins import list_plugins; ps = list_plugins();"
            "print(len(ps), 'torch' in sys.modules, 'transformers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [str(sum(len(v) for v in BUILTINS.values())), "False", "False"]
    kinds = {p.kind for p in list_plugins()}
    assert kinds == set(GROUPS) and all(p.source == "built-in" for p in list_plugins() if not p.group)


def test_unknown_names_and_args():
    with pytest.raises(PluginNotFoundError, match="unknown generator 'see4d'; available: none, opencv-inpaint, "
                                                  "diffusers-inpaint, see3d"):
        get_generator("see4d")
    with pytest.raises(ConfigError, match="unknown plugin kind"):
        list_plugins("teacher")


def test_missing_dependency_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers -> ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'dynarend-data\[transformers\]'"):
        get_language_encoder("clip", model="anything")
    monkeypatch.setitem(sys.modules, "diffusers", None)
    with pytest.raises(MissingDependencyError, match=r"'diffusers'.*pip install 'dynarend-data\[diffusers\]'"):
        require("diffusers", what="generator 'diffusers-inpaint'")


def test_third_party_distribution_from_entry_points(tmp_path):
    site = make_site(tmp_path, entry_points=ENTRY_POINTS)
    env = _env(site)
    listing = subprocess.run([str(DYNAREND), "plugins"], capture_output=True, text=True, env=env, check=True).stdout
    assert "upper" in listing and "throwaway-plugin 0.1" in listing and "throwaway_plugin:Paint" in listing
    assert "shadowed" in listing
    rows = json.loads(subprocess.run([str(DYNAREND), "plugins", "--json", "--kind", "generator"], capture_output=True,
                                     text=True, env=env, check=True).stdout)
    paint = next(r for r in rows if r["name"] == "paint")
    assert paint == {"kind": "generator", "name": "paint", "source": "throwaway-plugin 0.1",
                     "target": "throwaway_plugin:Paint", "group": "dynarend_data.generators", "shadowed": False}
    assert next(r for r in rows if r["name"] == "none" and r["group"])["shadowed"]
    code = ("from dynarend_data.plugins import get_language_encoder as g; e = g('upper', dim=2);"
            "f, m = e.encode(['ab']); print(e.name, f[0, :, 0].tolist(), m[0].tolist())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split("\n")[0] == "upper [65.0, 66.0, 0.0] [True, True, False]"
    # in this process (the site dir not on the path) the plugin does not exist
    with pytest.raises(PluginNotFoundError, match="available: hashing, clip"):
        get_language_encoder("upper")
