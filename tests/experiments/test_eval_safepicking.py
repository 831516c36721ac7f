"""eval_safepicking's worker processes at tiny size: workers=2 gives the serial run's episode records and GIF, a
rerun on the finished folder adds and rewrites nothing, a run that lost some episodes reruns only those, and a
negative ``workers`` or ``table_piles`` is a ValueError naming the key; ``table_piles`` limits the tables to the
first paired piles."""

import json
import math

import pytest

from experiments import eval_safepicking

TINY = ["methods=[idle,naive]", "with_errors=false", "n_resamples=50", "gif_frames=2", "gif_size=[32,24]"]


def _records(out) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "episodes").glob("0*.json"))}


def _same(a: dict, b: dict) -> bool:
    """Records equal: the same fields, numbers within 1e-9 absolute, the rest exactly."""
    if set(a) != set(b):
        return False
    for k, x in a.items():
        if isinstance(x, float) or isinstance(b[k], float):
            if not (math.isclose(x, b[k], rel_tol=0.0, abs_tol=1e-9) or (math.isnan(x) and math.isnan(b[k]))):
                return False
        elif x != b[k]:
            return False
    return True


def test_eval_workers_match_serial_and_resume(tmp_path):
    serial, par = tmp_path / "serial", tmp_path / "workers"
    eval_safepicking.main([f"out={serial}", *TINY, "workers=1"])  # generates the 3 tiny piles in serial/piles
    piles = f"piles.folder={serial / 'piles'}"
    res = eval_safepicking.main([f"out={par}", *TINY, piles, "workers=2"])
    a, b = _records(serial), _records(par)
    assert len(a) == 3 * 2 and sorted(a) == sorted(b)  # idle and naive, clean, on every pile
    assert all(_same(a[k], b[k]) for k in a), [k for k in a if not _same(a[k], b[k])]
    assert sorted(json.loads((par / "episodes" / "manifest.json").read_text())["items"]) == sorted(b)
    assert res["episodes"] == len(b) and res["config"]["workers"] == 2
    # GIFs: the first pile (id order) that resets, in both
    first = min(r["pile"] for r in a.values() if not r["skipped"])
    assert [p.name for p in (serial / "gifs").glob("*.gif")] == [f"pile_{first:05d}.gif"]
    assert [p.name for p in (par / "gifs").glob("*.gif")] == [f"pile_{first:05d}.gif"]

    # resume on the finished folder: nothing rerun, no episode rewritten (the manifest is rewritten on opening)
    stamps = {p.name: p.stat().st_mtime_ns for p in (par / "episodes").glob("0*.json")}
    items = json.loads((par / "episodes" / "manifest.json").read_text())["items"]
    again = eval_safepicking.main([f"out={par}", *TINY, piles, "workers=2"])
    assert {p.name: p.stat().st_mtime_ns for p in (par / "episodes").glob("0*.json")} == stamps
    assert json.loads((par / "episodes" / "manifest.json").read_text())["items"] == items
    assert again["episodes"] == len(b) and len(again["rows"]) == len(res["rows"]) == 2
    assert all(_same(x, y) for x, y in zip(again["rows"], res["rows"]))
    # the tables over the first paired pile only (table_piles), re-summarized from the finished folder
    one = eval_safepicking.main([f"out={par}", *TINY, piles, "workers=2", "table_piles=1"])
    assert one["piles"] == res["piles"][:1] and one["paired_all"] == len(res["piles"]) and one["rows"][0]["n"] == 1
    assert one["rows"][0]["translation"] == pytest.approx(b[f"{first:05d}_idle_clean"]["translation"])
    assert f"the first 1 by id of {len(res['piles'])}" in (par / "tables.md").read_text()

    # a run that stopped before recording the last pile's episodes: only those rerun, to the same records
    man = serial / "episodes" / "manifest.json"
    m = json.loads(man.read_text())
    lost = sorted(k for k in m["items"] if k.startswith("00002_"))
    man.write_text(json.dumps({**m, "items": {k: v for k, v in m["items"].items() if k not in lost}}))
    stamps = {k: (serial / "episodes" / f"{k}.json").stat().st_mtime_ns for k in a}
    eval_safepicking.main([f"out={serial}", *TINY, "workers=1"])
    rewritten = sorted(k for k in a if (serial / "episodes" / f"{k}.json").stat().st_mtime_ns != stamps[k])
    assert len(lost) == 2 and rewritten == lost and all(_same(a[k], v) for k, v in _records(serial).items())

    with pytest.raises(ValueError, match="workers must be >= 0, got -1"):
        eval_safepicking.main([f"out={tmp_path / 'bad'}", *TINY, "workers=-1"])
    with pytest.raises(ValueError, match="table_piles must be >= 0"):
        eval_safepicking.main([f"out={tmp_path / 'bad'}", *TINY, "table_piles=-1"])
