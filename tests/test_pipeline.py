"""Sample construction and the grain pipeline."""

import shutil

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from str2_jax.data import cache, pipeline, raster
from str2_jax.data.cache_source import WindowSource
from str2_jax.data.sample import SampleConfig, make_sample, perturbed_ego_track, to_ego_frame
from str2_jax.data.scenario import ScenarioError
from str2_jax.data.sources import synthetic


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("p") / "cache"
    settings = cache.Settings("synthetic", None, 16, 5, 2, 0.2, "raise")
    cache.build(settings, out, progress=False)
    return out


def batches(config, n, process=(0, 1), start_state=None):
    it = iter(pipeline.make_dataset(config, *process))
    if start_state is not None:
        it.set_state(start_state)
    out = [{k: np.array(v) for k, v in next(it).items()} for _ in range(n)]
    it.close()
    return out


def same(a, b):
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
        for x, y in zip(a, b, strict=True)
    )


# ---------------------------------------------------------------------- samples
def test_sample_fields_and_frame():
    s = synthetic.generate(12)
    t0 = 60
    smp = make_sample(s, t0, record=3)
    assert (
        smp["ego_past"].shape == (4, 7)
        and smp["target"].shape == (80, 3)
        and smp["target_valid"].all()
    )
    assert smp["raster_high"].shape == (58, 224, 28) and smp["record"] == 3 and smp["t0"] == 60
    e = s.agents.ego
    # the current frame is the origin, heading +x; the target is the logged future in that frame
    assert np.allclose(smp["ego_past"][-1, :4], 0.0, atol=1e-5)
    pose = (s.agents.x[e, t0], s.agents.y[e, t0], s.agents.yaw[e, t0])
    x, y, yaw = to_ego_frame(
        s.agents.x[e, t0 + 80], s.agents.y[e, t0 + 80], s.agents.yaw[e, t0 + 80], pose
    )
    assert np.allclose(smp["target"][-1], [x, y, yaw], atol=1e-4)
    speed = np.hypot(s.agents.vx[e, t0], s.agents.vy[e, t0])
    assert smp["ego_past"][-1, 4] == pytest.approx(speed, rel=1e-5)
    # past frames at -2, -1, -0.5 s lie behind the ego when it drives forward
    if speed > 2:
        assert smp["ego_past"][0, 0] < smp["ego_past"][2, 0] < 0


def test_yaw_rate_is_signed():
    """A left-turning ego has a positive yaw rate, a right-turning one a negative one."""
    found = set()
    for seed in range(40):
        s = synthetic.generate(seed)
        e = s.agents.ego
        for t0 in range(20, s.num_steps - 80, 10):
            rate = make_sample(s, t0)["ego_past"][-1, 6]
            turn = np.arctan2(
                np.sin(s.agents.yaw[e, t0] - s.agents.yaw[e, t0 - 2]),
                np.cos(s.agents.yaw[e, t0] - s.agents.yaw[e, t0 - 2]),
            )
            if abs(turn) > 0.02:
                assert np.sign(rate) == np.sign(turn)
                found.add(int(np.sign(rate)))
        if found == {-1, 1}:
            break
    assert found == {-1, 1}


def test_augmentation_perturbs_t0_and_blends_back():
    s = synthetic.generate(12)
    t0, cfg = 60, SampleConfig(augment=True, aug_probability=1.0)
    offset = np.array([0.4, -0.8, 0.05])
    x, y, yaw = perturbed_ego_track(s, t0, offset, cfg)
    e = s.agents.ego
    dx, dy, _ = to_ego_frame(
        x[t0], y[t0], yaw[t0], (s.agents.x[e, t0], s.agents.y[e, t0], s.agents.yaw[e, t0])
    )
    assert np.allclose([dx, dy, yaw[t0] - s.agents.yaw[e, t0]], offset, atol=1e-5)
    untouched = np.r_[np.arange(0, t0 - 20), np.arange(t0 + 30, s.num_steps)]
    assert np.allclose(x[untouched], s.agents.x[e, untouched], atol=1e-4)
    # halfway through the future blend, half the offset is left
    half = t0 + 15
    d = np.hypot(x[half] - s.agents.x[e, half], y[half] - s.agents.y[e, half])
    assert d == pytest.approx(0.5 * np.hypot(0.4, 0.8), rel=1e-3)
    a = make_sample(s, t0, config=cfg, rng=np.random.default_rng(1))
    b = make_sample(s, t0, config=cfg, rng=np.random.default_rng(1))
    plain = make_sample(s, t0)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["target"], plain["target"])
    # past the 3 s blend the target is the logged track, seen from the perturbed pose at t0
    rng = np.random.default_rng(1)
    rng.random()  # the draw that decides whether to augment
    drawn = rng.uniform(-1.0, 1.0, 3) * np.array(
        [cfg.aug_longitudinal_m, cfg.aug_lateral_m, cfg.aug_heading_rad]
    )
    px, py, pyaw = perturbed_ego_track(s, t0, drawn, cfg)
    logged = to_ego_frame(
        s.agents.x[e, t0 + 80],
        s.agents.y[e, t0 + 80],
        s.agents.yaw[e, t0 + 80],
        (px[t0], py[t0], pyaw[t0]),
    )
    assert np.allclose(a["target"][-1], logged, atol=1e-4)
    assert np.allclose(a["ego_past"][-1, :4], 0.0, atol=1e-5)  # centred on the perturbed ego
    ego_channel = raster.MAP_CHANNELS + 3 * raster.AGENT_CHANNELS + raster.AGENT_CHANNELS - 1
    assert raster.unpack(a["raster_high"])[ego_channel, 112, 112]


def test_augmentation_is_off_without_the_flag():
    s = synthetic.generate(12)
    a = make_sample(s, 60, rng=np.random.default_rng(1))
    b = make_sample(s, 60)
    assert all(np.array_equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------- pipeline
def test_order_is_deterministic_per_seed(cache_dir):
    cfg = pipeline.PipelineConfig(str(cache_dir), batch_size=2, seed=3)
    first = batches(cfg, 3)
    assert same(first, batches(cfg, 3))
    other = batches(pipeline.PipelineConfig(str(cache_dir), batch_size=2, seed=4), 3)
    assert not same(first, other)


def test_process_shards_are_disjoint_and_cover_an_epoch(cache_dir):
    n = len(WindowSource(cache_dir, "train"))
    cfg = pipeline.PipelineConfig(str(cache_dir), batch_size=1, seed=3, num_epochs=1)
    seen = []
    for p in range(2):
        it = iter(pipeline.make_dataset(cfg, p, 2))
        seen.append({(int(b["record"][0]), int(b["t0"][0])) for b in it})
        it.close()
    assert seen[0].isdisjoint(seen[1])
    assert len(seen[0]) + len(seen[1]) == n
    src = WindowSource(cache_dir, "train")
    assert seen[0] | seen[1] == set(zip(src.records.tolist(), src.t0.tolist(), strict=True))


def test_resume_reproduces_the_next_batches(cache_dir, tmp_path):
    cfg = pipeline.PipelineConfig(
        str(cache_dir), batch_size=2, seed=9, sample=SampleConfig(augment=True)
    )
    it = iter(pipeline.make_dataset(cfg, 0, 1))
    for _ in range(3):
        next(it)
    state = it.get_state()
    mngr = ocp.CheckpointManager(
        tmp_path / "ckpt",
        item_names=("data",),
        item_handlers={"data": grain.checkpoint.CheckpointHandler()},
    )
    mngr.save(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
    expected = [{k: np.array(v) for k, v in next(it).items()} for _ in range(5)]
    it.close()
    assert same(expected, batches(cfg, 5, start_state=state))  # grain's own state
    it2 = iter(pipeline.make_dataset(cfg, 0, 1))  # through orbax, as training checkpoints it
    mngr.restore(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(it2)))
    got = [{k: np.array(v) for k, v in next(it2).items()} for _ in range(5)]
    it2.close()
    assert same(expected, got)


def test_zero_and_two_workers_give_the_same_batches(cache_dir):
    base = pipeline.PipelineConfig(
        str(cache_dir), batch_size=2, seed=2, sample=SampleConfig(augment=True)
    )
    inline = batches(base, 4)
    two = batches(pipeline.PipelineConfig(**{**base.__dict__, "workers": 2}), 4)
    assert same(inline, two)


def _corrupt_record(cache_dir, tmp_path, record: int):
    """A copy of the cache whose `record` holds garbage (sizes fixed up so the manifest passes)."""
    import json

    copy = tmp_path / "bad"
    shutil.copytree(cache_dir, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    c = WindowSource(copy).cache
    shard = manifest["shards"][c.shard[record]]
    path = copy / shard["file"]
    reader = ArrayRecordReader(str(path))
    records = [reader.read([i])[0] for i in range(reader.num_records())]
    reader.close()
    records[c.index[record]] = b"garbage"
    path.unlink()
    writer = ArrayRecordWriter(str(path), cache.WRITER_OPTIONS)
    for r in records:
        writer.write(r)
    writer.close()
    shard["bytes"] = path.stat().st_size
    (copy / "manifest.json").write_text(json.dumps(manifest))
    return copy


def test_bad_record_is_named_or_skipped_and_counted(cache_dir, tmp_path, capsys):
    src = WindowSource(cache_dir, "train")
    bad_record = int(src.records[0])
    bad = _corrupt_record(cache_dir, tmp_path, bad_record)
    with pytest.raises(ScenarioError) as info:
        WindowSource(bad, "train")[0]
    assert ".array_record[" in info.value.file and "undecodable" in str(info.value)
    assert "data.on_error=skip" in str(info.value) and "np.str_" not in str(info.value)
    skipping = WindowSource(bad, "train", on_error="skip")
    item = skipping[0]
    assert item["record"] != bad_record and skipping.skipped == 1 and item["skipped"] == 1
    assert skipping[1]["skipped"] == 1  # window 1 is the bad record's too ...
    err = capsys.readouterr().err
    assert err.count(f"skipping record {bad_record}") == 1  # ... but the record is logged once
    cfg = pipeline.PipelineConfig(
        str(bad), batch_size=2, seed=1, on_error="skip", num_epochs=1, shuffle=False
    )
    it = iter(pipeline.make_dataset(cfg, 0, 1))
    batches_ = list(it)
    it.close()
    records = [int(r) for b in batches_ for r in b["record"]]
    assert bad_record not in records and len(records) == 2 * (len(src) // 2)
    bad_windows = int(np.sum(src.records == bad_record))
    assert sum(int(b["skipped"].sum()) for b in batches_) == bad_windows  # what train logs


def test_device_put_onto_the_batch_sharding(cache_dir):
    mesh = jax.make_mesh((8,), ("data",), axis_types=(jax.sharding.AxisType.Explicit,))
    sharding = NamedSharding(mesh, P("data"))
    host = batches(pipeline.PipelineConfig(str(cache_dir), batch_size=8, seed=0), 1)[0]
    dev = pipeline.device_put_batch(host, sharding)
    for k, v in dev.items():
        assert v.shape == host[k].shape and v.sharding.spec[0] == "data"
        assert len(v.addressable_shards) == 8 and v.addressable_shards[0].data.shape[0] == 1
        assert np.array_equal(np.asarray(v), host[k])
    frames = jax.jit(raster.frame_images)(dev["raster_high"])
    assert frames.shape == (8, 4, 224, 224, 34) and frames.dtype == bool
    assert pipeline.host_to_device_bytes(host) / 8 < 0.75e6


def test_a_window_limit_counts_the_scenarios_it_keeps(cache_dir):
    """`data.train_windows = k` keeps a fixed subset (the same whatever the seed, nested across k);
    the sweep's d_scenarios counts the scenarios of exactly those windows."""
    from str2_jax.scaling import results

    source = WindowSource(cache_dir, "train")
    kept = {}
    for k in (5, 12):
        ds = pipeline.fixed_subset(grain.MapDataset.source(source), k)
        kept[k] = [(w["record"], w["t0"]) for w in (ds[i] for i in range(k))]
    assert set(kept[5]) <= set(kept[12]) and len(set(kept[12])) == 12
    config = {"data": {"source": "cache", "cache_dir": str(cache_dir), "train_windows": 12}}
    counts = results.data_counts(config)
    assert counts == {"d_windows": 12, "d_scenarios": len({r for r, _ in kept[12]})}
    assert counts["d_scenarios"] < len(set(source.records.tolist()))  # a real subset of them
