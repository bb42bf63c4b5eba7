"""StateTransformer-2 as pure functions: `init`, `apply`, `loss`, `generate` over a dict pytree.

Sequence (fully causal, positions only through RoPE), per sample:

    context   F frames x [P patch tokens, 1 ego-state token]          F (P + 1) tokens
    (CPKS)    K candidate-proposal tokens, 80 chosen-proposal tokens   K + 80
    key points 5 tokens: the points at future steps 79, 39, 19, 9, 4   5
    states    80 query tokens                                          80

- patch tokens: one ViT shared by both canvases; a patch's token is [high-res | low-res] features
  (each ViT-width wide; projected to d when 2 x width != d).
- ego state (7 -> d), key points (2 -> d), candidate proposals (240 -> d), chosen-proposal points
  (3 -> d): Linear + Tanh. State tokens are one learned vector (their positions tell them apart).
- proposal logits [K]: residual-MLP head on the last candidate token. Key point i is read from the
  hidden state one position before its token (autoregressive). Trajectory [80, 3]: residual-MLP head
  on the 80 state positions, all in parallel.
- training feeds the ground-truth key points and the ground-truth-nearest proposal (teacher forcing);
  `generate` feeds its own predictions, with a KV cache.

Units: positions (and the ego speed) enter the embeddings divided by `position_scale_m` and the
heads' x, y are multiplied by it, so that the network works with O(1) numbers while a 100 m target
stays within reach of Adam's ~lr-sized steps (an equivalent parametrization of the original's raw
metres: scaling the first and last layers' weights).

With P = 196 (224 px canvases, 16 px patches) and K = 512: CKS 873 tokens, CPKS 1465, as in the paper.
Units: metres and radians in the t0 ego frame.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from einops import rearrange

from str2_jax.data import raster
from str2_jax.data.scenario import wrap_angle
from str2_jax.model import layers, moe, transformer, vit
from str2_jax.model.config import EGO_FEATURES, FUTURE, KEY_POINT_STEPS, ModelConfig

__all__ = ["EGO_FEATURES", "FUTURE", "KEY_POINT_STEPS", "ModelConfig"]


# ---------------------------------------------------------------------- parameters
def init_boxed(config: ModelConfig, rng: jax.Array) -> dict:
    """All parameters (f32), each boxed with its logical axes (layers.param)."""
    ks = jax.random.split(rng, 10)
    d, n = config.d_model, config.head_width
    p = {
        "vit": vit.init(config, ks[0]),
        "ego_embed": layers.init_dense(ks[1], EGO_FEATURES, d, ("ego_state", "embed")),
        "key_point_embed": layers.init_dense(ks[2], 2, d, ("point", "embed")),
        "state_query": layers.param(ks[3], (d,), layers.normal(0.02), ("embed",)),
        "backbone": transformer.init(config, ks[4]),
        "key_point_head": layers.init_head(ks[5], d, n, 2),
        "trajectory_head": layers.init_head(ks[6], d, n, 3),
    }
    if 2 * config.vit_width != d:
        p["patch_proj"] = layers.init_dense(ks[7], 2 * config.vit_width, d, ("vit_embed", "embed"))
    if config.sequence == "cpks":
        p["candidate_embed"] = layers.init_dense(ks[8], FUTURE * 3, d, ("trajectory", "embed"))
        p["proposal_point_embed"] = layers.init_dense(ks[9], 3, d, ("point", "embed"))
        p["proposal_head"] = layers.init_head(jax.random.fold_in(ks[9], 1), d, n, config.proposals)
    return p


def init(config: ModelConfig, rng: jax.Array) -> dict:
    """All parameters (f32), a nested dict of arrays; `logical_axes` names their axes."""
    return layers.unbox(init_boxed(config, rng))


def logical_axes(config: ModelConfig) -> dict:
    """Same structure as `init`'s output, with a tuple of logical axis names per parameter: the
    names each parameter was made with (read off `jax.eval_shape`, nothing allocated)."""
    return layers.axes_of(jax.eval_shape(lambda: init_boxed(config, jax.random.key(0))))


def abstract_params(config: ModelConfig, mesh: jax.sharding.Mesh) -> dict:
    """Same structure as `init`'s output, with a `jax.ShapeDtypeStruct` per parameter carrying the
    sharding its logical axes get on `mesh` (nothing allocated): what a checkpoint restores onto
    and the layout `init` is jitted into."""
    from str2_jax import parallel

    shapes = jax.eval_shape(lambda: init(config, jax.random.key(0)))
    shardings = parallel.param_shardings(logical_axes(config), shapes, mesh)
    return jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, shardings
    )


# ---------------------------------------------------------------------- sequence pieces
def context(config: ModelConfig, params: dict, batch: dict) -> jax.Array:
    """The context tokens [B, 788, d] (4 frames x (196 patches + the ego state)) of a batch: what
    `apply`, `loss` and `generate` start from, to compute once where two of them run on a batch."""
    return _context(params, batch, config, jnp.dtype(config.dtype))


def _context(params: dict, batch: dict, config: ModelConfig, dtype) -> jax.Array:
    """[B, F (P + 1), d]: per frame, the patch tokens then the ego-state token.

    The rasters arrive as the 58 distinct channels; the 26 map channels shared by the frames are
    patch-embedded once per canvas (`vit.embed_shared`), the frame images are never built."""
    planes = [
        raster.unpack(batch[k], batch[k].shape[-1] * 8) for k in ("raster_high", "raster_low")
    ]
    planes = rearrange(jnp.stack(planes, axis=1), "b canvas c h w -> (b canvas) c h w")
    B, F = batch["ego_past"].shape[0], config.frames
    shared = planes[:, : raster.MAP_CHANNELS]
    per_frame = rearrange(
        planes[:, raster.MAP_CHANNELS :], "n (f c) h w -> n f c h w", f=F, c=raster.AGENT_CHANNELS
    )
    tokens = vit.embed_shared(params["vit"], shared, per_frame, config, dtype)  # [B 2, F, P, w]
    feats = vit.encode(params["vit"], rearrange(tokens, "n f p w -> (n f) p w"), config)
    # a patch's token is [high-res | low-res] features
    feats = rearrange(feats, "(b canvas f) p w -> b f p (canvas w)", b=B, canvas=2, f=F)
    if "patch_proj" in params:
        feats = layers.dense(params["patch_proj"], feats)
    s = config.position_scale_m
    # x, y, z, yaw, speed, accel, yaw rate
    ego_scale = jnp.array([s, s, 1.0, 1.0, s, 1.0, 1.0], dtype)
    ego = jnp.tanh(layers.dense(params["ego_embed"], batch["ego_past"].astype(dtype) / ego_scale))
    ego = ego[:, :, None]
    return rearrange(jnp.concatenate([feats, ego], axis=2), "b f t d -> b (f t) d")


def _embed_points(p: dict, points: jax.Array, dtype, scale: jax.Array) -> jax.Array:
    return jnp.tanh(layers.dense(p, points.astype(dtype) / scale.astype(dtype)))


def _point_scale(config: ModelConfig, dims: int) -> jax.Array:
    """[dims]: the divisor of (x, y[, yaw]) inputs and the multiplier of (x, y[, yaw]) outputs."""
    s = config.position_scale_m
    return jnp.array([s, s, 1.0][:dims], jnp.float32)


def _trajectory_out(config: ModelConfig, raw: jax.Array) -> jax.Array:
    return raw.astype(jnp.float32) * _point_scale(config, raw.shape[-1])


def _embed_candidates(params: dict, proposals: jax.Array, config: ModelConfig, dtype) -> jax.Array:
    """[K, 80, 3] proposals -> [K, d] candidate tokens (each trajectory flattened to 240)."""
    scale = jnp.tile(_point_scale(config, 3), FUTURE)
    return _embed_points(
        params["candidate_embed"], proposals.reshape(proposals.shape[0], -1), dtype, scale
    )


def nearest_proposal(
    target: jax.Array, proposals: jax.Array, valid: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """ADE (m) of each proposal to each target [B, K] over valid steps, and the nearest index [B]."""
    if valid is not None:
        target = jnp.where(valid[..., None], target, 0.0)  # masked steps may hold NaN
    d = jnp.linalg.norm(target[:, None, :, :2] - proposals[None, :, :, :2], axis=-1)  # [B, K, 80]
    w = jnp.ones(target.shape[:2]) if valid is None else valid.astype(jnp.float32)
    ade = (d * w[:, None]).sum(-1) / jnp.maximum(w.sum(-1, keepdims=True), 1.0)
    return ade, jnp.argmin(ade, axis=-1)


def _states(params: dict, B: int, dtype) -> jax.Array:
    return jnp.broadcast_to(
        params["state_query"].astype(dtype), (B, FUTURE, params["state_query"].shape[0])
    )


# ---------------------------------------------------------------------- apply (teacher forced)
def apply(
    config: ModelConfig,
    params: dict,
    batch: dict,
    *,
    proposals: jax.Array | None = None,
    key_points: jax.Array | None = None,
    proposal_choice: jax.Array | None = None,
    context: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """One pass over the whole sequence.

    Feeds `key_points` [B, 5, 2] (default: the target's, teacher forcing) and, for CPKS, the
    proposal `proposal_choice` [B] (default: the target-nearest) from `proposals` [K, 80, 3].
    `context` [B, 788, d] is `context(config, params, batch)` when the caller has it already.
    Returns trajectory [B, 80, 3], key_points [B, 5, 2], proposal_logits [B, K] (CPKS) and the MoE
    metrics.
    """
    dtype = jnp.dtype(config.dtype)
    ctx = _context(params, batch, config, dtype) if context is None else context
    B = ctx.shape[0]
    pieces = [ctx]
    out: dict[str, Any] = {}
    if config.sequence == "cpks":
        if proposals is None:
            raise ValueError("a CPKS model needs `proposals` [K, 80, 3]")
        if proposal_choice is None:
            target, valid = _masked_target(batch)
            proposal_choice = nearest_proposal(target, proposals, valid)[1]
        cands = _embed_candidates(params, proposals, config, dtype)
        pieces += [
            jnp.broadcast_to(cands, (B, *cands.shape)),
            _embed_points(
                params["proposal_point_embed"],
                proposals[proposal_choice],
                dtype,
                _point_scale(config, 3),
            ),
        ]
        out["proposal_choice"] = proposal_choice
    if key_points is None:  # teacher forcing; a masked key point is fed as 0
        key_points = _masked_target(batch)[0][:, jnp.array(KEY_POINT_STEPS), :2]
    pieces += [
        _embed_points(params["key_point_embed"], key_points, dtype, _point_scale(config, 2)),
        _states(params, B, dtype),
    ]
    hidden, metrics, _ = transformer.apply(
        params["backbone"], jnp.concatenate(pieces, axis=1), config
    )
    if config.sequence == "cpks":
        out["proposal_logits"] = layers.head(
            params["proposal_head"], hidden[:, config.proposal_readout]
        ).astype(jnp.float32)
    out["key_points"] = _trajectory_out(
        config, layers.head(params["key_point_head"], hidden[:, config.key_point_readouts])
    )
    out["trajectory"] = _trajectory_out(
        config, layers.head(params["trajectory_head"], hidden[:, config.state_positions])
    )
    out["moe"] = metrics
    return out


# ---------------------------------------------------------------------- loss
def loss(
    config: ModelConfig,
    params: dict,
    batch: dict,
    *,
    proposals: jax.Array | None = None,
    context: jax.Array | None = None,
    per_sample: bool = False,
) -> tuple[jax.Array, dict]:
    """Total loss and its parts (each weight 1, as the original):
    trajectory = MSE of x, y (per coordinate) + mean squared wrapped yaw error, over valid steps;
    key_points = MSE of the 5 key points' x, y over the valid ones; proposal (CPKS) = soft
    cross-entropy against softmax(-ADE) with proposals farther than `proposal_mask_m` masked;
    + balance_coef x load-balancing loss (HF Mixtral's, pooled over layers) + z_coef x router z-loss.
    A masked target step never enters a term, whatever it holds (NaN included).

    `per_sample` adds metrics["per_sample"]: each row's sums and counts [B] of the trajectory and
    key-point terms (the evaluator pools them over a split and bootstraps them over scenarios)."""
    out = apply(config, params, batch, proposals=proposals, context=context)
    target, valid = _masked_target(batch)
    w = valid.astype(jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    err = jnp.where(valid[..., None], out["trajectory"] - target, 0.0)
    traj_xy = ((err[..., :2] ** 2).mean(-1) * w).sum() / n
    traj_yaw = ((wrap_angle(err[..., 2]) ** 2) * w).sum() / n
    kp_steps = jnp.array(KEY_POINT_STEPS)
    kp_w = w[:, kp_steps]
    kp_err = jnp.where(valid[:, kp_steps, None], out["key_points"] - target[:, kp_steps, :2], 0.0)
    kp = ((kp_err**2).mean(-1) * kp_w).sum() / jnp.maximum(kp_w.sum(), 1.0)
    m = out["moe"]
    parts = {"trajectory_xy": traj_xy, "trajectory_yaw": traj_yaw, "key_points": kp}
    total = (
        traj_xy
        + traj_yaw
        + kp
        + config.balance_coef * m["balance_loss"]
        + config.z_coef * m["z_loss"]
    )
    if config.sequence == "cpks":
        ade, _ = nearest_proposal(target, proposals, valid)
        far = ade > config.proposal_mask_m
        far = far & ~(ade == ade.min(-1, keepdims=True))  # always keep the nearest
        soft = jax.nn.softmax(jnp.where(far, -jnp.inf, -ade), axis=-1)
        prop = -(soft * jax.nn.log_softmax(out["proposal_logits"], axis=-1)).sum(-1).mean()
        parts["proposal"] = prop
        total = total + prop
    metrics = {
        **parts,
        **{k: m[k] for k in MOE_METRICS},
        "ade8": (jnp.linalg.norm(err[..., :2], axis=-1) * w).sum() / n,
        "total": total,
    }
    if per_sample:
        metrics["per_sample"] = {
            "trajectory_xy_sum": ((err[..., :2] ** 2).mean(-1) * w).sum(-1),
            "trajectory_steps": w.sum(-1),
            "key_points_sum": ((kp_err**2).mean(-1) * kp_w).sum(-1),
            "key_points_count": kp_w.sum(-1),
        }
    return total, metrics


def update_router_bias(config: ModelConfig, params: dict, expert_load: jax.Array) -> dict:
    """After an optimizer step: every layer's selection bias moved by `balance_bias_rate` against
    its load [L, E] in that step (no-op unless the config balances by bias)."""
    if config.balance_bias_rate <= 0:
        return params
    blocks = params["backbone"]["blocks"]
    rate = config.balance_bias_rate
    if isinstance(blocks, list):
        blocks = [
            {**b, "moe": {**b["moe"], "router_bias": moe.update_bias(
                b["moe"]["router_bias"], expert_load[i], rate
            )}}
            for i, b in enumerate(blocks)
        ]  # fmt: skip
    else:  # stacked [L, E] (scan_layers)
        bias = moe.update_bias(blocks["moe"]["router_bias"], expert_load, rate)
        blocks = {**blocks, "moe": {**blocks["moe"], "router_bias": bias}}
    return {**params, "backbone": {**params["backbone"], "blocks": blocks}}


# the MoE statistics `loss` reports: pooled losses and drops, and per layer [L] / [L, E] the load
MOE_METRICS = (
    "balance_loss",
    "z_loss",
    "dropped_fraction",
    "expert_load",
    "load_entropy",
    "load_max_over_uniform",
)


def _masked_target(batch: dict) -> tuple[jax.Array, jax.Array]:
    """target [B, 80, 3] f32 with masked steps zeroed (so no NaN reaches a gradient), valid [B, 80]."""
    target = batch["target"].astype(jnp.float32)
    valid = batch.get("target_valid", jnp.ones(target.shape[:2], bool)).astype(bool)
    return jnp.where(valid[..., None], target, 0.0), valid


# ---------------------------------------------------------------------- generate (KV cache)
def generate(
    config: ModelConfig,
    params: dict,
    batch: dict,
    *,
    proposals: jax.Array | None = None,
    context: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """Inference: one prefill over the context (and candidates), then the chosen proposal and the 5
    key points decoded with a KV cache, then the trajectory head over the 80 state positions.
    Returns trajectory [B, 80, 3], key_points [B, 5, 2], and for CPKS proposal_choice [B] and
    proposal_logits [B, K]. Refuses `moe_strategy="capacity"` (see `check_generates`)."""
    check_generates(config)
    dtype = jnp.dtype(config.dtype)
    ctx = _context(params, batch, config, dtype) if context is None else context
    B = ctx.shape[0]
    cache = transformer.init_cache(config, B, config.seq_len, dtype)
    out: dict[str, Any] = {}
    if config.sequence == "cpks":
        cands = _embed_candidates(params, proposals, config, dtype)
        ctx = jnp.concatenate([ctx, jnp.broadcast_to(cands, (B, *cands.shape))], axis=1)
    h, _, cache = transformer.apply(params["backbone"], ctx, config, cache=cache, index=0)
    index = ctx.shape[1]
    last = h[:, -1]
    if config.sequence == "cpks":
        logits = layers.head(params["proposal_head"], last).astype(jnp.float32)
        choice = jnp.argmax(logits, axis=-1)
        chunk = _embed_points(
            params["proposal_point_embed"], proposals[choice], dtype, _point_scale(config, 3)
        )
        h, _, cache = transformer.apply(params["backbone"], chunk, config, cache=cache, index=index)
        index += FUTURE
        last = h[:, -1]
        out.update(proposal_logits=logits, proposal_choice=choice)
    points = []
    for _ in KEY_POINT_STEPS:
        kp = _trajectory_out(config, layers.head(params["key_point_head"], last))  # [B, 2]
        points.append(kp)
        tok = _embed_points(params["key_point_embed"], kp[:, None], dtype, _point_scale(config, 2))
        h, _, cache = transformer.apply(params["backbone"], tok, config, cache=cache, index=index)
        index += 1
        last = h[:, -1]
    h, _, _ = transformer.apply(
        params["backbone"], _states(params, B, dtype), config, cache=cache, index=index
    )
    out["key_points"] = jnp.stack(points, axis=1)
    out["trajectory"] = _trajectory_out(config, layers.head(params["trajectory_head"], h))
    return out


def check_generates(config: ModelConfig) -> None:
    """Raises ValueError for a capacity (token-dropping) MoE: its drops depend on how many tokens a
    call holds, so the prefill and each decoding step would compute another function than training
    did. Evaluate such a model dropless, and say so (`dropless_for_inference`)."""
    if config.moe_strategy == "capacity":
        raise ValueError(
            "generate needs a dropless MoE: moe_strategy='capacity' drops tokens per call, so the "
            "cached decoding steps would not compute the trained function; use "
            "dropless_for_inference(config) (moe_strategy='dropless')"
        )


def dropless_for_inference(config: ModelConfig) -> ModelConfig:
    """The config `generate` accepts: a capacity MoE evaluated without drops (same parameters)."""
    if config.moe_strategy == "capacity":
        return dataclasses.replace(config, moe_strategy="dropless")
    return config


def example_batch(config: ModelConfig, batch_size: int, seed: int = 0) -> dict[str, jax.Array]:
    """A random batch in the pipeline's format (random raster bits, a random-walk target), for
    tests and benchmarks: rasters [B, 58, image, image / 8] uint8, ego_past [B, 4, 7], target [B, 80, 3]."""
    r = np.random.default_rng(seed)
    shape = (batch_size, raster.DISTINCT, config.image, config.image // 8)
    return {
        "raster_high": jnp.asarray(r.integers(0, 256, shape, dtype=np.uint8)),
        "raster_low": jnp.asarray(r.integers(0, 256, shape, dtype=np.uint8)),
        "ego_past": jnp.asarray(
            r.normal(size=(batch_size, config.frames, EGO_FEATURES)), jnp.float32
        ),
        "target": jnp.asarray(
            np.cumsum(r.normal(size=(batch_size, FUTURE, 3)) * 0.3, axis=1), jnp.float32
        ),
        "target_valid": jnp.ones((batch_size, FUTURE), bool),
    }


@dataclasses.dataclass(frozen=True)
class STR2:
    """The model as an object of pure methods bound to a config (what Flax's Module.init/apply are),
    with the signatures of the model issue: `apply(params, batch, *, train, rng)`,
    `loss(params, batch, rng)`, `generate(params, batch)`. Under `jax.set_mesh` they shard as the
    functions do."""

    config: ModelConfig

    def init(self, rng: jax.Array) -> dict:
        return init(self.config, rng)

    def apply(
        self,
        params: dict,
        batch: dict,
        *,
        train: bool = True,
        rng: jax.Array | None = None,
        proposals=None,
    ) -> dict:
        """Teacher-forced outputs when `train`, else `generate`'s. No dropout: `rng` is unused."""
        del rng
        if train:
            return apply(self.config, params, batch, proposals=proposals)
        return generate(self.config, params, batch, proposals=proposals)

    def loss(self, params: dict, batch: dict, rng: jax.Array | None = None, *, proposals=None):
        del rng
        return loss(self.config, params, batch, proposals=proposals)

    def generate(self, params: dict, batch: dict, *, proposals=None) -> dict:
        return generate(self.config, params, batch, proposals=proposals)
