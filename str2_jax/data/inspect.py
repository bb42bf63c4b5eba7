"""Render one sample of a cache as a picture: both canvases, channels composited in colours, the
ego's history and future overlaid, a legend.

    python -m str2_jax.data.inspect --cache DIR [--split train] --index I --out sample.png
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from str2_jax import cli
from str2_jax.data import raster
from str2_jax.data.cache_source import CacheError, WindowSource
from str2_jax.data.sample import SampleConfig, make_sample
from str2_jax.data.scenario import AgentType, MapType, ScenarioError, TrafficLight

# (distinct channel, RGB colour, opacity), drawn in this order
_LAYERS = [
    (raster.ROAD_TYPES + MapType.DRIVABLE_AREA, (0.80, 0.80, 0.80), 1.0),
    (raster.ROAD_TYPES + MapType.CARPARK_AREA, (0.70, 0.75, 0.85), 0.8),
    (raster.ROAD_TYPES + MapType.WALKWAYS, (0.90, 0.85, 0.70), 0.8),
    (raster.ROAD_TYPES + MapType.ROADBLOCK, (0.70, 0.70, 0.70), 0.5),
    (raster.ROAD_TYPES + MapType.ROADBLOCK_CONNECTOR, (0.65, 0.65, 0.72), 0.5),
    (raster.ROAD_TYPES + MapType.INTERSECTION, (0.60, 0.60, 0.68), 0.5),
    (raster.ROUTE, (0.55, 0.85, 0.55), 0.55),
    (raster.ROAD_TYPES + MapType.CROSSWALK, (0.10, 0.65, 0.65), 0.9),
    (raster.ROAD_TYPES + MapType.BOUNDARIES, (0.35, 0.35, 0.35), 1.0),
    (raster.ROAD_TYPES + MapType.LANE, (0.25, 0.45, 0.85), 1.0),
    (raster.ROAD_TYPES + MapType.LANE_CONNECTOR, (0.45, 0.30, 0.80), 1.0),
    (raster.ROUTE_LANES, (0.10, 0.60, 0.10), 1.0),
    (raster.ROAD_TYPES + MapType.STOP_LINE, (0.55, 0.00, 0.55), 1.0),
    (raster.LIGHTS + TrafficLight.GREEN, (0.00, 0.80, 0.00), 1.0),
    (raster.LIGHTS + TrafficLight.RED, (1.00, 0.00, 0.00), 1.0),
    (raster.LIGHTS + TrafficLight.YELLOW, (1.00, 0.80, 0.00), 1.0),
    (raster.LIGHTS + TrafficLight.UNKNOWN, (0.50, 0.50, 0.50), 1.0),
]
_AGENT_COLOURS = {
    AgentType.VEHICLE: (0.10, 0.30, 0.90),
    AgentType.PEDESTRIAN: (0.95, 0.45, 0.00),
    AgentType.BICYCLE: (0.00, 0.70, 0.70),
    AgentType.CONE: (1.00, 0.55, 0.10),
    AgentType.BARRIER: (0.50, 0.30, 0.10),
    AgentType.CONSTRUCTION_ZONE: (0.90, 0.75, 0.00),
    AgentType.GENERIC_STATIC: (0.40, 0.40, 0.40),
}
_EGO = (0.00, 0.00, 0.00)  # black: apart from the red light and the purple stop line


def composite(planes: np.ndarray) -> np.ndarray:
    """Distinct channels [58, H, W] bool -> an RGB image [H, W, 3] in [0, 1]."""
    img = np.ones((*planes.shape[1:], 3))

    def paint(mask, colour, alpha):
        m = mask[..., None] * alpha
        img[:] = img * (1 - m) + np.asarray(colour) * m

    for channel, colour, alpha in _LAYERS:
        paint(planes[channel], colour, alpha)
    for f in range(raster.FRAMES):  # older frames fainter
        alpha = 0.25 + 0.75 * (f + 1) / raster.FRAMES
        base = raster.MAP_CHANNELS + f * raster.AGENT_CHANNELS
        for kind, colour in _AGENT_COLOURS.items():
            paint(planes[base + kind], colour, alpha)
        paint(planes[base + raster.AGENT_CHANNELS - 1], _EGO, alpha)
    return img


def to_pixels(xy: np.ndarray, ppm: float, size: int) -> np.ndarray:
    """Ego-frame points [n, 2] (m) -> image (col, row) [n, 2] of a heading-up canvas."""
    c = size / 2
    return np.stack([c - ppm * xy[:, 1], c - ppm * xy[:, 0]], -1)


def render(
    sample: dict[str, np.ndarray],
    title: str,
    out: str,
    config: raster.RasterConfig = raster.RasterConfig(),
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches as mpatches
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 7.2), constrained_layout=True)
    for ax, key, ppm, name in zip(
        axes, ("raster_high", "raster_low"), config.ppm, ("high-res", "low-res"), strict=True
    ):
        planes = raster.unpack(sample[key], config.size)
        ax.imshow(composite(planes), interpolation="nearest")
        fut = to_pixels(sample["target"][:, :2], ppm, config.size)
        past = to_pixels(sample["ego_past"][:, :2], ppm, config.size)
        ax.plot(fut[:, 0], fut[:, 1], "-", color="magenta", lw=2, label="future (8 s target)")
        ax.plot(
            past[:, 0],
            past[:, 1],
            "o-",
            color="black",
            markerfacecolor="white",
            ms=4,
            lw=1,
            label="ego past (-2, -1, -0.5, 0 s)",
        )
        ax.set_title(f"{name}: {ppm:.2f} px/m, {config.size / ppm:.0f} m square")
        ax.set_xlim(0, config.size)
        ax.set_ylim(config.size, 0)
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [
        mpatches.Patch(color=c, label=raster.CHANNEL_NAMES[ch].replace("road: ", ""))
        for ch, c, _ in _LAYERS
    ]
    handles += [mpatches.Patch(color=c, label=k.name.lower()) for k, c in _AGENT_COLOURS.items()]
    handles += [mpatches.Patch(color=_EGO, label="ego")]
    handles += axes[0].get_legend_handles_labels()[0]
    fig.legend(handles=handles, loc="outside lower center", ncol=7, fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.data.inspect", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--cache", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--index", type=int, default=0, help="window index within the split")
    p.add_argument("--out", required=True)
    p.add_argument("--verify", action="store_true", help="check the shards' sha256 first")
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    try:
        source = WindowSource(a.cache, a.split)
        if a.verify:
            source.cache.verify()
    except CacheError as e:
        return cli.bad_input(e, a.verbose)
    if not 0 <= a.index < len(source):
        print(
            f"error: --index {a.index} is outside the {len(source)} {a.split} windows",
            file=sys.stderr,
        )
        return 2
    try:
        item = source[a.index]
    except ScenarioError as e:
        return cli.bad_input(e, a.verbose)
    scenario = item["scenario"]
    sample = make_sample(
        scenario, item["t0"], item["record"], SampleConfig(), prepared=item["plan"]
    )
    md = scenario.metadata
    title = f"{md.source}  {md.scenario_id}  ({md.location})  t0 = {item['t0'] * 0.1:.1f} s"
    render(sample, title, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
