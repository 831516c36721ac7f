"""Typed config overrides and atomic / resumable output."""

import json

import numpy as np
import pytest

from experiments.config import ConfigError, combine_levers, lever_file, load_config, parse_overrides
from sim import io as sio

DEFAULTS = {"n": 4, "lr": 0.001, "name": "a", "flag": False, "sizes": [1, 2], "opt": {"iters": 30, "lr": 0.01}, "maybe": None}


def test_overrides_typed_and_dotted():
    cfg = parse_overrides(DEFAULTS, ["n=8", "lr=1", "flag=true", "opt.iters=5", "sizes=[3,4,5]", "maybe=x", "name=12"])
    assert cfg["n"] == 8 and isinstance(cfg["n"], int)
    assert cfg["lr"] == 1.0 and isinstance(cfg["lr"], float)
    assert cfg["flag"] is True
    assert cfg["opt"] == {"iters": 5, "lr": 0.01}
    assert cfg["sizes"] == [3, 4, 5]
    assert cfg["maybe"] == "x" and cfg["name"] == "12"
    assert DEFAULTS["n"] == 4  # defaults untouched
    assert parse_overrides(DEFAULTS, ["sizes=7,8"])["sizes"] == [7, 8]


def test_unknown_key_lists_valid_ones():
    with pytest.raises(ConfigError, match="unknown config key 'nn'.*opt.iters"):
        parse_overrides(DEFAULTS, ["nn=3"])
    with pytest.raises(ConfigError, match="unknown config key 'opt.x'"):
        parse_overrides(DEFAULTS, ["opt.x=3"])


@pytest.mark.parametrize("bad", ["n=1.5", "n=abc", "flag=3", "lr=abc", "opt=3", "n"])
def test_bad_values_rejected(bad):
    with pytest.raises(ConfigError):
        parse_overrides(DEFAULTS, [bad])


def test_load_config_missing_file():
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("no_such_config_xyz")


def test_config_readonly_attribute_access(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("a: 1\nb:\n  c: 2.5\n")
    cfg = load_config(p, ["b.c=3"])
    assert cfg.a == 1 and cfg.b.c == 3.0 and cfg.to_dict() == {"a": 1, "b": {"c": 3.0}}
    with pytest.raises(AttributeError):
        cfg.a = 2
    with pytest.raises(AttributeError, match="valid keys"):
        _ = cfg.zzz


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "x.npz"
    sio.atomic_save_npz(path, a=np.arange(3))
    assert np.array_equal(np.load(path)["a"], np.arange(3))

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sio.os, "replace", boom)
    with pytest.raises(OSError, match="No space"):
        sio.atomic_save_npz(path, a=np.arange(5))
    monkeypatch.undo()
    assert np.array_equal(np.load(path)["a"], np.arange(3))  # old content intact
    assert [p.name for p in tmp_path.iterdir()] == ["x.npz"]  # temp file cleaned up


def test_sharded_output_resume_and_meta_guard(tmp_path):
    out = sio.ShardedOutput(tmp_path, {"seed": 1, "sizes": (1, 2)})
    out.add("shard0", {"n": 3})
    out.add_many({"shard1": None, "shard2": 5})
    again = sio.ShardedOutput(tmp_path, {"seed": 1, "sizes": [1, 2]})
    assert again.done == {"shard0", "shard1", "shard2"}
    assert json.loads((tmp_path / "manifest.json").read_text())["items"]["shard0"] == {"n": 3}
    with pytest.raises(ValueError, match=r"another job \(manifest meta differs in \['seed'\]\)"):
        sio.ShardedOutput(tmp_path, {"seed": 2, "sizes": [1, 2]})
    # nested and missing keys are named with their dotted path
    sio.ShardedOutput(tmp_path / "b", {"cfg": {"a": 1, "b": 2}, "seed": 1})
    with pytest.raises(ValueError, match=r"\['cfg.a', 'cfg.b \(missing in requested\)', 'cfg.c \(missing in existing\)'\]"):
        sio.ShardedOutput(tmp_path / "b", {"cfg": {"a": 3, "c": 2}, "seed": 1})


def test_combine_levers_merges_in_order_and_names_unknown_ones():
    table = {"a": ({"x": 1, "opts": {"p": 1, "q": 2}}, "pa"), "b": ({"x": 2, "opts": {"q": 3}, "l": [1]}, "pb")}
    assert combine_levers(table, "a") == table["a"]
    over, pred = combine_levers(table, "a+b")
    assert over == {"x": 2, "opts": {"p": 1, "q": 3}, "l": [1]} and pred == "combination of a, b"
    assert table["a"][0] == {"x": 1, "opts": {"p": 1, "q": 2}}  # the table is not modified
    with pytest.raises(ValueError, match=r"unknown levers \['c'\]"):
        combine_levers(table, "a+c")
    assert lever_file("out/x", "stream+dt6ms").as_posix() == "out/x/stream_and_dt6ms.json"
