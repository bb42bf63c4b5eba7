"""The cache build as an Apache Beam pipeline (DirectRunner here; Dataflow, Flink or Spark there).

    python -m str2_jax.data.cache --source nuplan --input DB_DIR --maps MAP_DIR --output DIR \
        --beam -- --runner=DirectRunner --direct_num_workers=4 --direct_running_mode=multi_processing

The pipeline's elements are shard numbers: `Create(missing shards) | Reshuffle | Map(build_shard)`,
each worker writing its shard's ArrayRecord file and summary into the build's partial folder, and
the launching process merges them (`cache.merge`) once the pipeline has finished. The output must
therefore be on a filesystem that every worker and the launcher see (NFS, Lustre, GCS FUSE).

Why not ArrayRecord's own Beam sink (`array_record.beam.arrayrecordio.WriteToArrayRecord`): it
writes with the fixed options 'group_size:1' (no zstd) and Beam assigns records to its shards in an
order of its choosing, so its files could be neither the same bytes as the local build nor indexed
by shard and position without reading them back. Building whole shards in the workers keeps one
writer, one record order and one set of bytes for every way of running the build.
"""

from __future__ import annotations

from pathlib import Path

from str2_jax.data import cache


def build(
    settings: cache.Settings, output: str | Path, beam_args: list[str], *, overwrite: bool = False
) -> dict:
    """Builds the missing shards of the cache with a Beam pipeline, then merges; the manifest."""
    try:
        import apache_beam as beam
        from apache_beam.options.pipeline_options import PipelineOptions
    except ImportError as e:
        raise SystemExit(
            f"error: --beam needs Apache Beam ({e}); pip install 'str2_jax[beam]'"
        ) from e
    p = cache.plan(settings, output, overwrite=overwrite)
    if isinstance(p, dict):
        return p
    missing = p.missing()
    if missing:
        options = PipelineOptions(beam_args or ["--runner=DirectRunner"])
        with beam.Pipeline(options=options) as pipeline:
            _ = (
                pipeline
                | "shards" >> beam.Create(missing)
                | "spread" >> beam.Reshuffle()
                | "build"
                >> beam.Map(lambda k, plan=p: cache.build_shard(plan, k, report=_no_report))
            )
    return cache.merge(p, output)


def _no_report(n: int) -> None:
    """Beam counts elements itself; a shard's scenarios are not reported one by one."""
