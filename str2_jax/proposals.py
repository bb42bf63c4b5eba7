"""K-means trajectory proposals for CPKS: `python -m str2_jax.proposals --cache DIR --k 512 --out proposals.npy`.

The ego-frame futures of the cache's training windows (80 x (x, y, yaw): metres, metres, radians,
flattened to 240 numbers, as the paper clusters them) are clustered by scikit-learn's mini-batch
K-means with batches of 1000 (the paper's setting), for `--epochs` shuffled passes. Windows with an
unlogged future step are left out. Deterministic per `--seed`. Writes the centres [K, 80, 3]
float32 (the file a CPKS config's `proposals_path` names) and, with `--plot`, a figure of them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from str2_jax import cli
from str2_jax.data.cache_source import WindowSource
from str2_jax.data.sample import logged_future


def futures(cache_dir: str | Path, split: str = "train", progress: bool = True) -> np.ndarray:
    """[N, 80, 3] float32: the fully logged ego futures of the split's windows, in window order."""
    source = WindowSource(cache_dir, split)
    out = []
    records = np.unique(source.records)
    it = records
    if progress:
        from tqdm import tqdm

        it = tqdm(records, desc="futures", unit="scenario")
    for record in it:
        scenario = source.cache.scenario(int(record))
        for t0 in source.t0[source.records == record]:
            traj, valid = logged_future(scenario, int(t0))
            if valid.all():
                out.append(traj)
    return np.stack(out) if out else np.zeros((0, 80, 3), np.float32)


def kmeans(
    trajectories: np.ndarray,
    k: int,
    *,
    batch: int = 1000,
    epochs: int = 10,
    seed: int = 0,
    progress: bool = True,
) -> np.ndarray:
    """Mini-batch K-means centres [k, T, 3] of `trajectories` [N, T, 3] (N >= k)."""
    n = len(trajectories)
    if n < k:
        raise ValueError(f"{n} trajectories cannot make {k} clusters (need at least k)")
    x = trajectories.reshape(n, -1).astype(np.float64)
    from sklearn.cluster import MiniBatchKMeans  # only here: train imports load_proposals

    model = MiniBatchKMeans(n_clusters=k, batch_size=batch, random_state=seed, n_init=3)
    rng = np.random.default_rng(seed)
    chunks = []
    for _ in range(epochs):
        order = rng.permutation(n)
        first = max(batch, k)  # the first chunk initialises the centres: it needs k points
        chunks.append(order[:first])
        chunks += [order[i : i + batch] for i in range(first, n, batch)]
    it = chunks
    if progress:
        from tqdm import tqdm

        it = tqdm(chunks, desc=f"k-means k={k}", unit="batch")
    for idx in it:
        model.partial_fit(x[idx])
    return model.cluster_centers_.reshape(k, *trajectories.shape[1:]).astype(np.float32)


def plot(centres: np.ndarray, path: str | Path, title: str = "") -> None:
    """The centres' x-y paths (x forward, y left, metres) in one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lateral, longitudinal = -centres[..., 1], centres[..., 0]
    span = max(np.ptp(lateral), 1.0) / max(np.ptp(longitudinal), 1.0)
    # a figure shaped like the data, so that the equal-aspect plot fills it
    fig, ax = plt.subplots(figsize=(float(np.clip(7.0 * span, 2.5, 12.0)) + 1.2, 7.5))
    for c in centres:
        ax.plot(-c[:, 1], c[:, 0], lw=0.6, alpha=0.6)
    ax.set_xlabel("lateral (m, right positive)")
    ax.set_ylabel("longitudinal (m)")
    ax.set_aspect("equal")
    ax.set_title(title or f"{len(centres)} K-means proposals (8 s ego futures)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def load_proposals(config, model):
    """The CPKS proposals [K, 80, 3] float32 of a run config's `proposals_path` for `model` (a
    ModelConfig; None for CKS); errors name the file."""
    import jax

    from str2_jax.model.config import FUTURE

    if model.sequence != "cpks":
        return None
    path = Path(config.proposals_path)
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: proposals file not found (make it with python -m str2_jax.proposals)"
        )
    props = np.load(path, allow_pickle=False)
    if props.shape != (model.proposals, FUTURE, 3):
        raise ValueError(
            f"{path}: proposals of shape {props.shape}, the model wants {(model.proposals, FUTURE, 3)}"
        )
    return jax.numpy.asarray(props, jax.numpy.float32)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.proposals", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--cache", required=True, help="cache folder (python -m str2_jax.data.cache)")
    p.add_argument("--k", type=int, default=512)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help=".npy file of the centres [K, 80, 3]")
    p.add_argument("--plot", help="also draw the centres into this PNG")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    try:
        trajs = futures(a.cache, progress=not a.no_progress)
        centres = kmeans(
            trajs, a.k, batch=a.batch, epochs=a.epochs, seed=a.seed, progress=not a.no_progress
        )
    except ValueError as e:
        return cli.bad_input(e, a.verbose)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    np.save(a.out, centres)
    if a.plot:
        plot(centres, a.plot)
    print(f"{a.out}: {a.k} proposals from {len(trajs)} training futures of {a.cache}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
