"""A long-lived worker (Ray actor, pool process) builds a plugin once per configuration, not once per recording."""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

from dynarend_data.augment.stage import AugmentConfig, run_augment
from dynarend_data.formats import AugmentTrajectory


def test_same_config_reuses_the_built_plugin_and_outputs_do_not_change(augmented_dataset: Path, tmp_path: Path,
                                                                         monkeypatch) -> None:
    from dynarend_data import plugins

    (tmp_path / "counting_plugin.py").write_text(textwrap.dedent('''
        BUILT = []

        class Counting:
            name = "counting"
            device = "cpu"
            batch_size = 4

            def __init__(self, value=9):
                self.value = int(value)
                BUILT.append(self)

            def config(self):
                return {"value": self.value}

            def generate(self, reference, warped):
                out = warped.rgb.copy()
                out[~warped.mask] = self.value
                return out
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(plugins.BUILTINS["generator"], "counting", "counting_plugin:Counting")
    import counting_plugin

    runs = []
    for name in ("a", "b"):  # two "recordings" processed one after the other in one process
        ds = tmp_path / name
        shutil.copytree(augmented_dataset, ds)
        run_augment(AugmentConfig(trajectories=1, frames=3, resolution=32, generator="counting"), ds)
        runs.append(ds)
    assert len(counting_plugin.BUILT) == 1
    # another configuration builds a new one (and drops the old)
    ds = tmp_path / "c"
    shutil.copytree(augmented_dataset, ds)
    run_augment(AugmentConfig(trajectories=1, frames=3, resolution=32, generator="counting",
                              generator_args={"value": 3}), ds)
    assert len(counting_plugin.BUILT) == 2
    # reuse changed nothing: both recordings got the same completed views
    a = sorted((runs[0] / "augment").rglob("generated/counting/rgb/*.png"))
    b = sorted((runs[1] / "augment").rglob("generated/counting/rgb/*.png"))
    assert a and [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    traj = next((runs[1] / "augment").rglob(AugmentTrajectory.FILENAME))
    assert any(o.plugin == "counting" for o in AugmentTrajectory.load(traj).outputs)
