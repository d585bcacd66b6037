"""downstream.py's row cache holds data, not code: rows/<key>/records.pt is read with weights_only loading (its
numpy arrays round-trip as tensors), and a crafted, truncated or foreign file is named with its row, set aside
as *.damaged and recomputed."""
import os
import pickle

import numpy as np
import pytest
import torch

import downstream

# the stack is left untrained (the cache's logic does not depend on the weights): a row is the held-out run
FLAGS = ["--tiny", "--steps", "1", "--warmup", "1", "--batch_size", "2", "--train_scenes", "2", "--val_scenes", "1",
         "--seeds", "1", "--det_boot", "2"]


class RunsCode:
    """A pickle that runs a shell command when it is loaded."""
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture
def cached_row(tmp_path, monkeypatch, one_thread):
    """-> (run: main on out_dir tmp_path -> (result, log text), calls: the finetunes so far, records.pt of the
    first run)."""
    calls = []
    monkeypatch.setattr(downstream, "fit", lambda *a, **k: calls.append(a[0]) or 0.0)
    monkeypatch.setattr(downstream, "save_figure", lambda *a, **k: None)

    def run():
        out = downstream.main(FLAGS + ["--out_dir", str(tmp_path)])
        with open(tmp_path / "log.txt") as f:
            return out, f.read()
    first, _ = run()
    (path,) = (tmp_path / "rows").glob("*/records.pt")
    return run, calls, path, first


def test_cached_records_load_as_data_and_give_the_same_numbers(cached_row):
    run, calls, path, first = cached_row
    recs = torch.load(path, map_location="cpu", weights_only=True)     # no object but data in the file
    assert isinstance(recs, list) and recs[0][0]["plan"] is not None
    n = len(calls)
    again, log = run()
    assert len(calls) == n and f"[scratch s0] cached: {path}" in log      # read, not recomputed
    assert again["rows"] == first["rows"]
    back = downstream.from_stored(downstream.to_stored(x := {"a": (np.arange(3.0), [np.ones((2, 2), np.int64)])}))
    assert isinstance(back["a"], tuple) and type(back["a"][0]) is np.ndarray and back["a"][1][0].dtype == np.int64
    assert np.array_equal(back["a"][0], x["a"][0])


def test_a_crafted_records_file_runs_no_code_and_is_recomputed(cached_row, tmp_path):
    run, calls, path, first = cached_row
    marker = tmp_path / "MARKER"
    torch.save({"records": RunsCode(marker)}, path)
    with open(tmp_path / "plain.pkl", "wb") as f:                      # the same payload as a bare pickle
        pickle.dump(RunsCode(marker), f, protocol=2)
    assert not marker.exists()
    n = len(calls)
    again, log = run()
    assert not marker.exists()                                         # nothing ran
    assert f"[scratch s0] damaged cache entry {path}" in log and os.path.exists(f"{path}.damaged")
    assert len(calls) > n and path.exists() and again["rows"] == first["rows"]   # recomputed, same numbers
    torch.load(path, weights_only=True)
    os.replace(tmp_path / "plain.pkl", path)
    run()
    assert not marker.exists() and f"damaged cache entry {path}" in open(tmp_path / "log.txt").read()


@pytest.mark.parametrize("damage", ["truncated", "foreign"])
def test_a_damaged_records_file_is_named_with_its_row_and_set_aside(cached_row, damage):
    run, calls, path, first = cached_row
    if damage == "truncated":
        raw = path.read_bytes()
        path.write_bytes(raw[:len(raw) // 2])
    else:
        torch.save({"w": torch.ones(3)}, path)                         # a torch file, not records
    again, log = run()
    line = next(x for x in log.splitlines() if "damaged cache entry" in x)
    assert line.startswith("[scratch s0]") and str(path) in line and "set aside as *.damaged" in line
    assert os.path.exists(f"{path}.damaged") and again["rows"] == first["rows"]
