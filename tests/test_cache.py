import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import grain
import numpy as np
import pytest
from conftest import AV2_FORECASTING, AV2_SENSOR, NUSCENES

from str2_jax.data import cache
from str2_jax.data.cache_source import CacheError, ScenarioCache, WindowSource
from str2_jax.data.raster import prepare_map
from str2_jax.data.scenario import Scenario, ScenarioError
from str2_jax.data.sources import synthetic


def synthetic_settings(n=12, seed=3, shards=3, **kw):
    return cache.Settings(
        source="synthetic", input=None, num_scenarios=n, seed=seed, shards=shards,
        val_fraction=kw.pop("val_fraction", 0.25), on_error=kw.pop("on_error", "raise"),
    )  # fmt: skip


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("c") / "synthetic"
    manifest = cache.build(synthetic_settings(), out, progress=False)
    return out, manifest


def test_round_trip_is_bit_exact(built):
    out, manifest = built
    c = ScenarioCache(out)
    assert len(c) == 12 == manifest["counts"]["scenarios"]
    for k in range(12):
        expected = synthetic.generate_batch(
            [synthetic.scenario_seed(3, k)], ids=[f"synthetic-3-{k}"]
        )[0]
        assert Scenario.from_bytes(c.raw(k)).to_bytes() == expected.to_bytes()
        scenario, plan = c.scenario_and_plan(k)
        assert scenario.to_bytes() == expected.to_bytes()
        want = prepare_map(expected).to_arrays()
        assert all(np.array_equal(v, want[n]) for n, v in plan.to_arrays().items())
    c.verify()


def test_manifest_windows_and_split(built):
    out, manifest = built
    c = ScenarioCache(out)
    assert [s["records"] for s in manifest["shards"]] == [4, 4, 4]
    train, val = WindowSource(out, "train"), WindowSource(out, "val")
    assert (
        len(train) == manifest["counts"]["windows_train"]
        and len(val) == manifest["counts"]["windows_val"]
    )
    assert len(train) > 0 and len(val) > 0
    # the window index is what windows_of() says for each stored scenario
    expected = []
    for k in range(len(c)):
        t0s, _ = cache.windows_of(c.scenario(k))
        expected += [(k, int(t)) for t in t0s]
    pairs = [*zip(train.records.tolist(), train.t0.tolist(), strict=True)]
    pairs += zip(val.records.tolist(), val.t0.tolist(), strict=True)
    got = sorted(pairs)
    assert got == sorted(expected)
    # splits by scenario id, identical when recomputed
    for k in range(len(c)):
        assert c.split[k] == cache.split_of(c.scenario_ids[k], 0.25)
    assert set(train.records.tolist()).isdisjoint(val.records.tolist())
    for key in ("source", "package_version", "schema", "window_stride", "static_ego_m"):
        assert key in manifest["settings"]


def test_static_windows_are_dropped(tmp_path):
    out = tmp_path / "nu"
    settings = cache.Settings("scenarionet", str(NUSCENES), None, None, 1, 0.0, "raise")
    manifest = cache.build(settings, out, progress=False)
    c = ScenarioCache(out)
    assert manifest["counts"]["scenarios"] == 2
    assert manifest["counts"]["static_windows_dropped"] == sum(
        cache.windows_of(c.scenario(k))[1] for k in range(2)
    )


def test_rerun_is_idempotent_and_builds_are_reproducible(built, tmp_path, capsys):
    out, manifest = built
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    again = cache.build(synthetic_settings(), out, progress=False)
    assert again == manifest
    assert "nothing to do" in capsys.readouterr().err
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()} == before
    other = tmp_path / "other"
    cache.build(synthetic_settings(), other, progress=False)
    assert {p.name: p.read_bytes() for p in other.iterdir()} == {k: v[1] for k, v in before.items()}


def test_other_settings_need_overwrite(built):
    out, _ = built
    with pytest.raises(SystemExit, match="--overwrite"):
        cache.build(synthetic_settings(seed=4), out, progress=False)


def test_a_cache_of_an_older_synthetic_world_is_refused_and_the_default_one_rebuilt(
    tmp_path, capsys
):
    from str2_jax import config as cfg
    from str2_jax.data.sources.synthetic.config import WORLD_VERSION

    c = cfg.base()
    c.data.cache_dir, c.data.synthetic_scenarios = str(tmp_path / "synthetic"), 6
    out = Path(cfg.ensure_data(c))
    fresh = files(out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["settings"]["synthetic_world"] == WORLD_VERSION
    del manifest["settings"]["synthetic_world"]  # what a world version 1 build wrote
    (out / "manifest.json").write_text(json.dumps(manifest))
    next(out.glob("scenarios-*.array_record")).write_bytes(b"version 1's scenarios")
    settings = cache.Settings(**{
        k: v for k, v in json.loads((out / "manifest.json").read_text())["settings"].items()
        if k in cache.Settings.__dataclass_fields__
    })  # fmt: skip
    with pytest.raises(SystemExit, match="other settings; pass --overwrite"):
        cache.build(settings, out, progress=False)
    capsys.readouterr()
    cfg.ensure_data(c)  # the train CLI's default cache: rebuilt, with a line saying why
    err = capsys.readouterr().err
    assert "built by another version of the synthetic world" in err and "world 1" in err, err
    assert files(out) == fresh
    # other settings (not only other code) at that path are the user's: refused, not replaced
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["settings"]["val_fraction"] = 0.5
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SystemExit, match="other settings; pass --overwrite"):
        cfg.ensure_data(c)


def files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())}


def test_an_interrupted_build_keeps_its_finished_shards_and_resumes_to_the_same_bytes(
    built, tmp_path, monkeypatch
):
    out = tmp_path / "cut"
    legacy = tmp_path / ".cut.partial-999999"  # left by an interrupted build of version <= 0.4
    legacy.mkdir()
    real, calls = synthetic.generate_batch, []

    def dying(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if killed while shard 1 of 3 is written
        return real(*args, **kw)

    monkeypatch.setattr(synthetic, "generate_batch", dying)
    with pytest.raises(KeyboardInterrupt):
        cache.build(synthetic_settings(), out, progress=False)
    assert not out.exists()
    partial = tmp_path / ".cut.partial"
    with pytest.raises(CacheError, match="no manifest"):
        ScenarioCache(partial)  # a partial build does not read as a cache
    assert [p.name for p in partial.glob("part-*.json")] == ["part-00000.json"]
    first = partial / "scenarios-00000-of-00003.array_record"
    kept = first.stat().st_mtime_ns
    monkeypatch.setattr(synthetic, "generate_batch", real)
    cache.build(synthetic_settings(), out, progress=False)
    assert not partial.exists() and not legacy.exists()
    assert (out / first.name).stat().st_mtime_ns == kept  # shard 0 was not built again
    assert files(out) == files(built[0])
    # a partial folder of other settings is not mixed in: it is removed
    cache.plan(synthetic_settings(seed=9), tmp_path / "other")
    (tmp_path / ".other.partial" / "part-00000.json").write_text("{}")
    cache.build(synthetic_settings(), tmp_path / "other", progress=False)
    assert files(tmp_path / "other") == files(built[0])


def test_workers_and_beam_write_the_same_cache_and_merge_names_missing_shards(
    built, tmp_path, capsys
):
    reference = files(built[0])
    cache.build(synthetic_settings(), tmp_path / "w2", progress=False, workers=2)
    assert files(tmp_path / "w2") == reference
    args = ["--source", "synthetic", "--num-scenarios", "12", "--seed", "3", "--shards", "3",
            "--val-fraction", "0.25", "--no-progress"]  # fmt: skip
    assert cache.main([*args, "--output", str(tmp_path / "m"), "--merge"]) == 2
    assert "3 of 3 shards are not built yet (0, 1, 2)" in capsys.readouterr().err
    beam = ["--output", str(tmp_path / "beam"), "--beam", "--", "--runner=DirectRunner"]
    assert cache.main([*args, *beam]) == 0
    assert files(tmp_path / "beam") == reference


def test_the_slurm_template_builds_the_same_cache(built, tmp_path):
    helpers = Path(__file__).parent / "helpers"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    shutil.copy(helpers / "fake_sbatch.py", bin_dir / "sbatch")
    (bin_dir / "sbatch").chmod(0o755)
    out = tmp_path / "slurm"
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "TASKS": "2",
        "CPUS": "1",
        "PYTHON": sys.executable,
        "CACHE_ARGS": f"--source synthetic --num-scenarios 12 --seed 3 --shards 3 "
        f"--val-fraction 0.25 --output {out}",
    }
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        ["bash", str(root / "launch" / "slurm_cache.sh")],
        env=env, cwd=tmp_path, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "task 1 of 2: shards 1..2 built" in r.stderr and "array job 1000" in r.stdout
    assert files(out) == files(built[0])


def test_a_worker_error_names_the_file(tmp_path):
    """Which of the three bad files a worker reaches first depends on the two workers' timing:
    whichever it is, the error names that file and its cause, and nothing is left half-built."""
    d = _bad_inputs(tmp_path)
    settings = cache.Settings("scenarionet", str(d), None, None, 4, 0.0, "raise")
    causes = r"(evil\.pkl.*refused to load class|nan\.pkl.*tracks\[ego\]\.state\.x|short\.pkl.*shorter than)"
    with pytest.raises(ScenarioError, match=causes):
        cache.build(settings, tmp_path / "out", progress=False, workers=2)
    assert not (tmp_path / "out").exists()
    assert not (tmp_path / "pwned").exists()  # the hostile class never ran


def test_a_truncated_shard_is_refused(built, tmp_path):
    out, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shard = next(copy.glob("*.array_record"))
    shard.write_bytes(shard.read_bytes()[:1000])
    with pytest.raises(CacheError, match="wrong size"):
        ScenarioCache(copy)


def test_a_corrupt_record_names_its_shard_and_index(built, tmp_path):
    out, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    c = ScenarioCache(copy)
    c._source = {5: b"not a scenario"}  # what a decoding failure looks like to the reader
    with pytest.raises(ScenarioError) as info:
        c.scenario(5)
    assert "scenarios-00001-of-00003.array_record[1]" in info.value.file
    assert "undecodable" in str(info.value)


def _bad_inputs(tmp_path: Path) -> Path:
    """One good nuScenes scene and three bad pickles: a hostile class, NaN positions, too short."""
    from test_real_readers import _Exploit, _scene_dict

    d = tmp_path / "mixed"
    d.mkdir()
    shutil.copy(NUSCENES / "nuscenes_2/0.pkl", d / "good.pkl")
    evil = _scene_dict()
    evil["metadata"]["x"] = _Exploit(str(tmp_path / "pwned"))
    (d / "evil.pkl").write_bytes(pickle.dumps(evil))
    (d / "nan.pkl").write_bytes(pickle.dumps(_scene_dict(nan=True)))
    (d / "short.pkl").write_bytes(pickle.dumps(_scene_dict(T=60)))
    return d


def test_on_error_skip_keeps_the_good_and_counts_the_bad(tmp_path, capsys):
    d = _bad_inputs(tmp_path)
    settings = cache.Settings("scenarionet", str(d), None, None, 2, 0.0, "skip")
    manifest = cache.build(settings, tmp_path / "out", progress=False)
    assert manifest["counts"]["scenarios"] == 1 and manifest["counts"]["rejected"] == 3
    reasons = {Path(r["input"]).name: r["reason"] for r in manifest["rejected"]}
    assert "refused to load class" in reasons["evil.pkl"]
    assert "tracks[ego].state.x" in reasons["nan.pkl"]
    assert "shorter than" in reasons["short.pkl"]
    err = capsys.readouterr().err
    assert err.count("skipped ") == 3
    assert ScenarioCache(tmp_path / "out").scenario(0).metadata.scenario_id == "scene-0757"
    assert not (tmp_path / "pwned").exists()


def test_cli_raise_names_the_file_and_writes_nothing(tmp_path):
    d = _bad_inputs(tmp_path)
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "str2_jax.data.cache", "--source", "scenarionet", "--input", str(d),
         "--output", str(out), "--no-progress"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode == 2
    assert (
        "evil.pkl" in r.stderr
        and "refused to load class" in r.stderr
        and "--on-error skip" in r.stderr
    )
    assert not out.exists()


def test_cli_builds_real_av2_cache(tmp_path):
    src = tmp_path / "av2"
    shutil.copytree(AV2_FORECASTING, src / AV2_FORECASTING.name)
    shutil.copytree(AV2_SENSOR, src / AV2_SENSOR.name)
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "str2_jax.data.cache", "--source", "av2", "--input", str(src),
         "--output", str(out), "--no-progress", "--shards", "2"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert "2 scenarios (0 rejected)" in r.stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert {s["records"] for s in manifest["shards"]} == {1}
    assert {row for row in ScenarioCache(out).scenario_ids} == {
        "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
        AV2_SENSOR.name,
    }


def test_window_source_with_grain(built):
    out, _ = built
    source = WindowSource(out, "train")
    ds = grain.MapDataset.source(source).seed(7).shuffle()
    first = [ds[i]["record"] * 1000 + ds[i]["t0"] for i in range(len(ds))]
    again = grain.MapDataset.source(WindowSource(out, "train")).seed(7).shuffle()
    assert first == [again[i]["record"] * 1000 + again[i]["t0"] for i in range(len(again))]
    assert sorted(first) == sorted((source.records * 1000 + source.t0).tolist())
    # picklable without the open reader, as grain worker processes need
    clone = pickle.loads(pickle.dumps(source))
    assert clone.cache._source is None
    assert clone[3]["scenario"].to_bytes() == source[3]["scenario"].to_bytes()
    item = source[0]
    assert 20 <= item["t0"] <= item["scenario"].num_steps - 81


def test_window_source_is_thread_safe(built):
    from concurrent.futures import ThreadPoolExecutor

    out, _ = built
    source = WindowSource(out, "train")
    serial = [source[i]["scenario"].to_bytes() for i in range(len(source))]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(lambda i: source[i]["scenario"].to_bytes(), range(len(source))))
    assert threaded == serial


def test_missing_split_and_missing_cache(built, tmp_path):
    out, _ = built
    with pytest.raises(CacheError, match="unknown split"):
        WindowSource(out, "test")
    with pytest.raises(CacheError, match="no manifest"):
        ScenarioCache(tmp_path)
    assert os.path.isdir(out) and np.all(ScenarioCache(out).split >= 0)
