"""Typed configs (dataclass schemas, YAML defaults, dotted overrides) and atomic / resumable output."""

import dataclasses
import importlib.resources
import json
import pathlib
import tomllib
from typing import Any, Literal, Optional

import numpy as np
import pytest
import yaml

import configs
from experiments import config as cf
from experiments.config import ConfigError, combine_levers, from_mapping, lever_file, load_config
from sim import io as sio

ROOT = pathlib.Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class Opt(cf.Config):
    iters: int
    lr: float


@dataclasses.dataclass(frozen=True)
class Cfg(cf.Config):
    n: int
    lr: float
    name: str
    flag: bool
    sizes: list[int]
    opt: Opt
    maybe: Optional[str]
    mode: Literal["a", "b"]
    pair: tuple[float, float]
    extra: dict[str, Any]
    tail: int = 7  # a field with its own default may be left out of the mapping


RAW = {"n": 4, "lr": 0.001, "name": "a", "flag": False, "sizes": [1, 2], "opt": {"iters": 30, "lr": 0.01},
       "maybe": None, "mode": "a", "pair": [1, 2], "extra": {"k": 1}}


def load(over):
    return from_mapping(Cfg, cf.apply_overrides(Cfg, RAW, over))


def test_from_mapping_types_nested_groups():
    c = from_mapping(Cfg, RAW)
    assert isinstance(c.opt, Opt) and c.opt.iters == 30 and c.tail == 7
    assert c.pair == (1.0, 2.0) and isinstance(c.pair, tuple) and isinstance(c.pair[0], float)
    assert c.to_dict()["opt"] == {"iters": 30, "lr": 0.01} and c["n"] == 4 and c.replace(n=5).n == 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.n = 3


def test_overrides_typed_and_dotted():
    c = load(["n=8", "lr=1", "flag=true", "opt.iters=5", "sizes=[3,4,5]", "maybe=x", "name=12", "mode=b",
              "pair=3,4", "extra.k=2", "extra.new=[1]", "--tail=1"])
    assert c.n == 8 and isinstance(c.n, int) and c.lr == 1.0 and isinstance(c.lr, float) and c.flag is True
    assert c.opt == Opt(5, 0.01) and c.sizes == [3, 4, 5] and c.maybe == "x" and c.name == "12" and c.mode == "b"
    assert c.pair == (3.0, 4.0) and c.extra == {"k": 2, "new": [1]} and c.tail == 1
    assert load(["sizes=7,8"]).sizes == [7, 8] and load(["maybe=null"]).maybe is None
    assert RAW["n"] == 4 and RAW["opt"]["iters"] == 30  # defaults untouched


def test_unknown_and_missing_keys_list_valid_ones():
    with pytest.raises(ConfigError, match="unknown config key 'nn'.*opt.iters"):
        load(["nn=3"])
    with pytest.raises(ConfigError, match="unknown config key 'opt.x'"):
        load(["opt.x=3"])
    with pytest.raises(ConfigError, match="unknown config key 'opt.x'; valid keys: .*opt.iters"):
        from_mapping(Cfg, {**RAW, "opt": {"iters": 1, "lr": 1.0, "x": 1}})
    with pytest.raises(ConfigError, match=r"missing config keys \['opt.lr'\]"):
        from_mapping(Cfg, {**RAW, "opt": {"iters": 1}})


@pytest.mark.parametrize("bad, msg", [("n=1.5", "n: expected an int"), ("n=abc", "n: expected an int"),
                                      ("flag=3", "flag: expected a bool"), ("lr=abc", "lr: expected a float"),
                                      ("opt=3", "opt is a group"), ("n", "not key=value"),
                                      ("mode=c", "mode='c' is not a valid choice; valid: a, b"),
                                      ("pair=[1,2,3]", "pair: expected 2 values"), ("sizes=[1,x]", r"sizes\[1\]"),
                                      ("n=null", "n: expected int, got null"), ("n.x=1", "n is not a group")])
def test_bad_values_rejected(bad, msg):
    with pytest.raises(ConfigError, match=msg):
        load([bad])


def test_load_config_missing_name():
    with pytest.raises(ConfigError, match="does not exist; known: .*gen_piles"):
        cf.load_yaml("no_such_config_xyz")
    with pytest.raises(ConfigError, match="no config named 'no_such_config_xyz'"):
        load_config("no_such_config_xyz")


def _yaml_keys(d, prefix=""):
    out = []
    for k, v in d.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out += _yaml_keys(v, prefix + k + ".")
    return out


@pytest.mark.parametrize("name", configs.names())
def test_every_yaml_loads_into_its_dataclass_with_exactly_its_keys(name):
    """configs/<name>.yaml states every key of configs/<name>.py once: no key missing, none extra."""
    raw = yaml.safe_load(configs.read_text(name))
    cls = cf.schema(name)
    cfg = from_mapping(cls, raw)  # types check
    assert sorted(_yaml_keys(raw)) == sorted(cf.valid_keys(cls))
    assert not [f for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING]  # defaults: YAML only
    assert from_mapping(cls, cfg.to_dict()) == cfg  # round trip


def test_every_script_has_a_config():
    scripts = sorted(p.stem for p in (ROOT / "experiments").glob("*.py") if p.stem not in ("__init__", "config", "harness"))
    assert scripts == configs.names() and len(scripts) >= 16  # every script has its schema + YAML


def test_configs_are_package_data_found_by_importlib_resources():
    """A non-editable install finds the YAML defaults from any folder: configs/ is a package listed in pyproject,
    its *.yaml are package data, and the loader reads them through importlib.resources (not a repo path)."""
    py = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "configs*" in py["packages"]["find"]["include"] and py["package-data"]["configs"] == ["*.yaml"]
    res = importlib.resources.files("configs") / "gen_piles.yaml"
    assert res.is_file() and configs.read_text("gen_piles") == res.read_text()
    assert "CONFIG_DIR" not in vars(cf)  # no path next to the source tree


def test_renamed_keys_are_gone():
    for name in configs.names():
        keys = cf.valid_keys(cf.schema(name))
        assert not {"jax_cache_dir", "object_set", "native_threads", "root"} & set(keys), name
    assert "compile_cache" in cf.valid_keys(cf.schema("gen_piles")) and "objects" in cf.valid_keys(cf.schema("bench_drops"))


def test_sharded_output_stores_resolved_paths(tmp_path, monkeypatch):
    """The same folder named by another path (relative, with ..) is the same job."""
    (tmp_path / "models").mkdir()
    monkeypatch.chdir(tmp_path)
    sio.ShardedOutput(tmp_path / "out", {"objects_dir": "models", "seed": 1}, path_keys=("objects_dir",))
    meta = json.loads((tmp_path / "out" / "manifest.json").read_text())["meta"]
    assert meta["objects_dir"] == str(tmp_path / "models")
    again = sio.ShardedOutput(tmp_path / "out", {"objects_dir": str(tmp_path / "x" / ".." / "models"), "seed": 1},
                              path_keys=("objects_dir",))
    assert again.meta == meta
    with pytest.raises(ValueError, match="another job"):
        sio.ShardedOutput(tmp_path / "out", {"objects_dir": "other", "seed": 1}, path_keys=("objects_dir",))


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
