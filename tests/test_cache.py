from dataclasses import dataclass, field

import numpy as np
import pytest

from every9d.cache import cached, config_key
from every9d.errors import InputError


@dataclass
class Cfg:
    a: int = 1
    device: str = field(default="cpu", metadata={"cache": False})


def test_cache_hits_and_recomputes_on_config_change(tmp_path):
    calls = []

    def compute(v):
        def f():
            calls.append(v)
            return np.arange(v)

        return f

    save = lambda x, p: np.save(p, x)
    load = lambda p: np.load(p)
    x, hit = cached(tmp_path, "s", Cfg(3), compute(3), save, load, ext="npy")
    assert not hit and x.tolist() == [0, 1, 2]
    x, hit = cached(tmp_path, "s", Cfg(3, device="cuda"), compute(3), save, load, ext="npy")
    assert hit and calls == [3]  # the device does not change the key
    x, hit = cached(tmp_path, "s", Cfg(4), compute(4), save, load, ext="npy")
    assert not hit and len(x) == 4 and calls == [3, 4]
    assert config_key(Cfg(3)) != config_key(Cfg(4))
    assert not list(tmp_path.glob(".*tmp*"))


def test_key_form_computed_once_gives_the_same_key():
    from every9d.alignment.config import AlignConfig
    from every9d.cache import key_form
    from every9d.geometry import Similarity
    from every9d.pipeline.tasks import align_artifact

    assert key_form(Cfg(3, device="cuda")) == {"a": 3}  # the device is not part of the key
    assert config_key({"x": Cfg(3), "y": [1, 2]}) == config_key({"x": key_form(Cfg(3)), "y": [1, 2]})
    assert config_key({"x": Cfg(3)}) != config_key({"x": key_form(Cfg(4))})
    ac, T = AlignConfig(), Similarity(dst="world:r", src="obj")
    args = ("surface-1.npz", "r", "surface-2.npz", T, np.ones(3))
    w = ac.pose_confidence_weights
    assert align_artifact(ac, *args) == align_artifact(key_form(ac), *args, pose_confidence_weights=w)
    assert align_artifact(ac, *args) != align_artifact(AlignConfig(n_hypotheses=ac.n_hypotheses + 1), *args)
    with pytest.raises(TypeError, match="pose_confidence_weights"):
        align_artifact(key_form(ac), *args)  # a key form cannot name the pose confidence on its own


def test_the_pose_confidence_names_alignments_but_not_pairs():
    """Other pose-confidence weights re-propagate every alignment (its stored confidence changes) but
    realign no pair (a pair's result does not depend on them)."""
    from every9d.alignment.config import AlignConfig
    from every9d.geometry import Similarity
    from every9d.pipeline.tasks import align_artifact, pair_artifact

    ac = AlignConfig()
    other = AlignConfig(pose_confidence_weights=tuple(2.0 * w for w in ac.pose_confidence_weights))
    pair_args = ("surface-1.npz", "r", "surface-2.npz")
    args = (*pair_args, Similarity(dst="world:r", src="obj"), np.ones(3))
    assert pair_artifact(ac, *pair_args) == pair_artifact(other, *pair_args)
    assert align_artifact(ac, *args) != align_artifact(other, *args)
    with pytest.raises(InputError, match="pose_confidence_weights"):
        AlignConfig(pose_confidence_weights=(1.0, 2.0))


def test_a_default_resolved_late_is_part_of_the_key(monkeypatch):
    """AlignConfig.appearance_weight None is resolved by the surfaces' feature backend: changing that table must change
    every artifact name made with it (never reuse a pair aligned with the old weight), and an explicit
    weight must not depend on it."""
    from every9d.alignment import config as align_config
    from every9d.alignment.config import AlignConfig
    from every9d.pipeline.tasks import pair_artifact

    args = ("surface-1.npz", "r", "surface-2.npz")
    before = (
        pair_artifact(AlignConfig(), *args),
        config_key(AlignConfig()),
        config_key(AlignConfig(appearance_weight=0.3)),
    )
    monkeypatch.setitem(align_config.APPEARANCE_WEIGHT_BY_BACKEND, "efficientnet-lite0", 0.15)
    assert AlignConfig().appearance_weight_for({"feature_backend": {"backend": "efficientnet-lite0"}}) == 0.15
    assert pair_artifact(AlignConfig(), *args) != before[0]
    assert config_key(AlignConfig()) != before[1]
    assert config_key(AlignConfig(appearance_weight=0.3)) == before[2]


def test_renamed_and_added_fields_keep_the_keys_of_existing_artifacts():
    import dataclasses

    from every9d.cache import config_key, key_form

    @dataclasses.dataclass(frozen=True)
    class Before:
        n_frames: int = 32
        other: float = 0.5

    @dataclasses.dataclass(frozen=True)
    class After:  # n_frames renamed, a new option added
        sample_frames: int = dataclasses.field(default=32, metadata={"key_name": "n_frames"})
        other: float = 0.5
        new_option: float = dataclasses.field(default=1.0, metadata={"omit_default": True})

    assert config_key(After()) == config_key(Before())
    assert config_key(After(sample_frames=8)) == config_key(Before(n_frames=8))
    assert config_key(After(new_option=0.0)) != config_key(Before())  # once set, it is part of the key
    assert key_form(After(new_option=0.0))["new_option"] == 0.0

    @dataclasses.dataclass(frozen=True)
    class Later:  # the new option's default changed from 1.0 to 4.0: omitted at 1.0, its old value
        sample_frames: int = dataclasses.field(default=32, metadata={"key_name": "n_frames"})
        other: float = 0.5
        new_option: float = dataclasses.field(default=4.0, metadata={"omit_default": True, "omit_value": 1.0})

    assert config_key(Later(new_option=1.0)) == config_key(Before())  # the old artifacts' settings: same keys
    assert config_key(Later()) != config_key(Before())  # the new default is not read back as the old one
    assert config_key(Later()) == config_key(After(new_option=4.0))
