"""The scene cache (pools.render): rendered samples are read back from out_dir/scenes/<key>.pt bit for bit, the
key follows the seed, the scenes, the world config and the world's code, and a damaged, foreign or crafted
file runs no code: it is named in the log, set aside as *.damaged and rendered again."""
import os
import pickle
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

import downstream
import pools
import sources
import train
from cli import RunConfig
from crisp import CRISPConfig
from data import SceneConfig, SyntheticScenes

# a world small enough to render in a blink: 2 cameras of 8 x 16 pixels, 4 x 32 LiDAR beams, 4 keyframes
WORLD = SceneConfig(history=1, n_future=1, n_keyframes=4, n_cam=2, img_hw=(8, 16), lidar_n_beams=4,
                    lidar_n_azimuth=32, map_hw=(4, 6))


class RunsCode:
    """A pickle that runs a shell command when it is loaded."""
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def assert_same(a, b, where="sample"):
    """a and b equal bit for bit: the same types, tensors of the same dtype, shape, strides and values."""
    assert type(a) is type(b), where
    if torch.is_tensor(a):
        assert a.dtype == b.dtype and a.shape == b.shape and a.stride() == b.stride() and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@pytest.fixture
def renders(monkeypatch):
    """-> calls: the sample indices SyntheticScenes.__getitem__ rendered so far."""
    calls, getitem = [], SyntheticScenes.__getitem__
    monkeypatch.setattr(SyntheticScenes, "__getitem__", lambda ds, i: calls.append(i) or getitem(ds, i))
    return calls


def no_render(monkeypatch):
    def refuse(ds, i):
        raise AssertionError("rendered, not read from the cache")
    monkeypatch.setattr(SyntheticScenes, "__getitem__", refuse)


def test_cached_samples_equal_freshly_rendered_ones_bit_for_bit(tmp_path, monkeypatch):
    ds = SyntheticScenes(WORLD, seed=3, n_scenes=2, stride=1)             # 2 scenes x 2 keyframes
    fresh = [ds[i] for i in range(len(ds))]
    lines = []
    first = pools.render(ds, 1, str(tmp_path), lines.append, "the test scenes")
    (path,) = (tmp_path / "scenes").glob("*.pt")
    assert path.name == pools.scene_key(ds) + ".pt"
    assert lines == [lines[0]] and lines[0].startswith("scenes: rendered the test scenes in ")
    assert lines[0].endswith(f" -> {path}")
    no_render(monkeypatch)
    again = pools.render(SyntheticScenes(WORLD, seed=3, n_scenes=2, stride=1), 1, str(tmp_path), lines.append, "x")
    assert lines[1] == f"scenes: cached {path} (x)"
    assert_same(first, fresh)
    assert_same(again, fresh)
    assert {"map_masks", "images", "radar", "img_shape", "ego_to_global", "scene_seed"} <= set(again[0])


def test_make_pool_caches_in_the_runs_out_dir_and_only_with_a_run(tmp_path, monkeypatch, renders):
    cfg = CRISPConfig.preset("tiny")
    tc = train.PretrainConfig(run=RunConfig(out_dir=str(tmp_path / "run")))
    first = pools.make_pool(cfg, 7, 2, log=lambda *a: None, tc=tc)
    assert renders == [0, 1] and len(list((tmp_path / "run" / "scenes").glob("*.pt"))) == 1
    assert_same(pools.make_pool(cfg, 7, 2, log=lambda *a: None, tc=tc), first)
    assert renders == [0, 1]                                                  # read, not rendered
    monkeypatch.chdir(tmp_path)
    assert_same(pools.make_pool(cfg, 7, 2, log=lambda *a: None), first)      # no run: rendered, nothing written
    assert renders == [0, 1, 0, 1] and sorted(os.listdir(tmp_path)) == ["run"]


def test_downstream_pools_read_both_pools_from_the_cache(tmp_path, monkeypatch):
    preset, over, tc = downstream.parse_args(["--tiny", "--train_scenes", "2", "--val_scenes", "1",
                                              "--out_dir", str(tmp_path)])
    cfg = CRISPConfig.preset(preset, n_cam=2, img_h=16, img_w=32)
    dc = downstream.stack_config(cfg, tc.data)
    pool, val, groups = downstream.downstream_pools(cfg, tc, dc, lambda *a: None)
    assert len(list((tmp_path / "scenes").glob("*.pt"))) == 2                # the training pool, the held-out scenes
    no_render(monkeypatch)
    lines = []
    pool2, val2, groups2 = downstream.downstream_pools(cfg, tc, dc, lines.append)
    assert [x.split(" (")[0].split(" ")[1] for x in lines] == ["cached", "cached"]
    assert_same((pool2, val2, groups2), (pool, val, groups))
    assert pool[0]["map_masks"].shape[1:] == tuple(dc.map_hw)


def test_the_key_follows_the_seed_the_scenes_the_world_and_its_code(tmp_path, monkeypatch):
    """Another seed, scene count, stride or world setting, or an edit of any file the world is rendered by
    (in a copy of the sources), gives another key, and so a new render."""
    assert {"data.py", "world.py", "roads.py", "profiles.py", "road_users.py", "raycast.py",
            "targets.py"} <= set(pools.RENDER_SOURCES)
    assert not {"crisp.py", "pools.py", "train.py"} & set(pools.RENDER_SOURCES)   # the model's code is not the world's
    ds = SyntheticScenes(WORLD, seed=3, n_scenes=2)
    key = pools.scene_key(ds)
    assert pools.scene_key(SyntheticScenes(WORLD, seed=3, n_scenes=2)) == key
    others = [SyntheticScenes(WORLD, seed=4, n_scenes=2), SyntheticScenes(WORLD, seed=3, n_scenes=3),
              SyntheticScenes(WORLD, seed=3, n_scenes=2, stride=1),
              SyntheticScenes(replace(WORLD, radar_dropout=0.1), seed=3, n_scenes=2),
              SyntheticScenes(replace(WORLD, map_hw=None), seed=3, n_scenes=2)]
    assert len({key, *map(pools.scene_key, others)}) == 1 + len(others)
    for f in pools.RENDER_SOURCES:
        shutil.copy(os.path.join(sources.SOURCE_DIR, f), tmp_path / f)
    monkeypatch.setattr(sources, "SOURCE_DIR", str(tmp_path))
    assert pools.scene_key(ds) == key                                         # the same code, elsewhere
    for f in ("world.py", "raycast.py", "targets.py"):                       # world.py reached through data.py
        with open(tmp_path / f, "a") as fh:
            fh.write("\n# an edit\n")
        assert pools.scene_key(ds) != key, f
        key = pools.scene_key(ds)


@pytest.mark.parametrize("damage", ["truncated", "foreign", "other samples", "crafted", "plain pickle"])
def test_a_damaged_or_crafted_cache_file_runs_no_code_and_is_rendered_again(tmp_path, damage, renders):
    ds = SyntheticScenes(WORLD, seed=3, n_scenes=2)
    first = pools.render(ds, 1, str(tmp_path), lambda *a: None, "x")
    (path,) = (tmp_path / "scenes").glob("*.pt")
    marker = tmp_path / "MARKER"
    if damage == "truncated":
        raw = path.read_bytes()
        path.write_bytes(raw[:len(raw) // 2])
    elif damage == "foreign":
        torch.save({"w": torch.ones(3)}, path)                               # a torch file, not samples
    elif damage == "other samples":
        torch.save(pools.render(SyntheticScenes(WORLD, seed=5, n_scenes=2), 1, None, lambda *a: None, "x"), path)
    elif damage == "crafted":
        torch.save([{"images": RunsCode(marker)}], path)
    else:                                                                     # the same payload as a bare pickle
        with open(path, "wb") as f:
            pickle.dump(RunsCode(marker), f, protocol=2)
    n = len(renders)
    lines = []
    again = pools.render(ds, 1, str(tmp_path), lines.append, "x")
    assert not marker.exists()                                                # nothing ran
    assert lines[0].startswith(f"[scenes] damaged cache entry {path} (") and "set aside as *.damaged" in lines[0]
    assert lines[1].startswith("scenes: rendered x in ") and lines[1].endswith(f" -> {path}")
    assert (tmp_path / "scenes" / f"{path.name}.damaged").exists() and len(renders) == n + len(ds)
    assert_same(again, first)
    assert_same(pools.read_scenes(str(path), ds), first)                     # the new file is whole


def test_the_stored_form_round_trips_numpy_arrays_and_refuses_other_objects():
    x = {"a": (np.arange(3.0), [np.ones((2, 2), np.int64), torch.ones(2, dtype=torch.bool)]), "b": None, "c": "s"}
    back = sources.from_stored(sources.to_stored(x))
    assert type(back["a"]) is tuple and type(back["a"][0]) is np.ndarray and back["a"][1][0].dtype == np.int64
    assert np.array_equal(back["a"][0], x["a"][0]) and torch.equal(back["a"][1][1], x["a"][1][1])
    assert back["b"] is None and back["c"] == "s"
    with pytest.raises(TypeError, match=r"x\['a'\]\[1\]: expected a tensor.*got numpy.float64"):
        sources.to_stored({"a": [1, np.float64(2.0)]})
    with pytest.raises(TypeError, match="got the key 3"):
        sources.to_stored({3: 1})
