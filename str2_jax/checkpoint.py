"""Checkpoints: an orbax CheckpointManager over the train state and the grain iterator state.

One checkpoint (`<workdir>/checkpoints/<step>/`) holds five items:
- `params`, `opt_state`: the sharded arrays (orbax StandardSave: each process writes its shards).
- `train`: {"step"}. Checkpoints written before 2026-12-17 also hold an unused "rng" there; they
  restore as they are (the key is read and dropped).
- `data`: the grain iterator's state, one JSON file per process (grain's CheckpointHandler).
- `meta`: JSON: the step and the resolved model config, checked on resume and by `evaluate`.

orbax writes each checkpoint into a temporary folder and renames it when complete, so a crash or
SIGKILL mid-save leaves the previous checkpoint as the latest. Saves are asynchronous: the arrays
are copied to host memory and written by a background thread while training goes on; the grain
state is captured when `save` is called (it must match the batches consumed so far).
Restoring takes target shardings from the caller, so a checkpoint written on one mesh restores
onto another (other device count, other axis sizes).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp

from str2_jax.model import layers

ITEMS = ("params", "opt_state", "train", "data", "meta")


class CheckpointMismatch(ValueError):
    """A checkpoint whose parameters do not fit the config: names the parameter."""


class CheckpointUnreadable(RuntimeError):
    """A checkpoint that cannot be read (corrupt or truncated files): names the step, the reason
    and the other steps in the folder."""


WRITE_ERRORS = ("No space left on device", "Disk quota exceeded", "Read-only file system")


def is_write_failure(e: BaseException) -> bool:
    """An OS error writing a workdir, raw (metrics) or wrapped by orbax / TensorStore (saves)."""
    text = str(e)
    return (
        isinstance(e, OSError)
        or "RESOURCE_EXHAUSTED" in text
        or any(n in text for n in WRITE_ERRORS)
    )


def failure_reason(e: BaseException) -> str:
    """One line for a failed save: the OS error when there is one (orbax and TensorStore wrap it
    in long messages), else the first line."""
    text = str(e)
    for needle in WRITE_ERRORS:
        if needle in text:
            return needle
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return next((line.strip() for line in text.splitlines() if line.strip()), type(e).__name__)[
        :200
    ]


def steps_on_disk(directory: str | Path) -> list[int]:
    """The finished checkpoint steps in a checkpoints folder (orbax's numbered folders)."""
    d = Path(directory)
    return (
        sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())
        if d.is_dir()
        else []
    )


def _unreadable(mngr: ocp.CheckpointManager, step: int, e: Exception) -> CheckpointUnreadable:
    reason = next((line.strip() for line in str(e).splitlines() if line.strip()), type(e).__name__)
    others = [s for s in steps_on_disk(mngr.directory) if s != step]
    return CheckpointUnreadable(
        f"{mngr.directory}/{step}: cannot be read ({type(e).__name__}: {reason[:200]}); "
        f"other checkpoints here: {', '.join(map(str, others)) or 'none'}"
    )


def remove_unfinished(directory: str | Path) -> list[Path]:
    """Deletes the temporary folders of saves that never completed (a kill during an async
    write leaves `<step>.orbax-checkpoint-tmp*`). orbax would try to reuse such a folder for the
    same step and fail; nothing finished is in them. Returns what was removed."""

    d = Path(directory)
    stale = sorted(p for p in d.glob("*.orbax-checkpoint-tmp*") if p.is_dir()) if d.is_dir() else []
    for p in stale:
        shutil.rmtree(p)
    return stale


def set_aside_after(directory: str | Path, step: int) -> list[Path]:
    """Renames the checkpoints newer than `step` to `<step>.set-aside` (nothing is deleted), so
    that a run resumes from `step`; returns the new paths."""
    moved = []
    for s in steps_on_disk(directory):
        if s > step:
            src = Path(directory) / str(s)
            dst = src.with_name(f"{s}.set-aside")
            k = 1
            while dst.exists():
                dst, k = src.with_name(f"{s}.set-aside-{k}"), k + 1
            src.rename(dst)
            moved.append(dst)
    return moved


class IteratorState:
    """A frozen copy of a grain iterator's state, in the shape grain's CheckpointHandler expects
    (`get_state`/`set_state` of bytes), so an async save writes the state of the moment of `save`."""

    def __init__(self, state: dict | None = None):
        self.state = state

    def get_state(self) -> bytes:
        return json.dumps(self.state).encode()

    def set_state(self, state: bytes) -> None:
        self.state = json.loads(state)

    def start_prefetch(self) -> None:  # called by grain's handler after restore
        pass


def _handlers() -> dict[str, ocp.CheckpointHandler]:
    return {
        "params": ocp.StandardCheckpointHandler(),
        "opt_state": ocp.StandardCheckpointHandler(),
        "train": ocp.StandardCheckpointHandler(),
        "data": grain.checkpoint.CheckpointHandler(),
        "meta": ocp.JsonCheckpointHandler(),
    }


def manager(
    directory: str | Path, *, keep: int = 3, async_save: bool = True, read_only: bool = False
) -> ocp.CheckpointManager:
    """A CheckpointManager for `directory` (created if needed) keeping the last `keep` checkpoints."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else keep,
        save_interval_steps=0 if read_only else 1,
        enable_async_checkpointing=async_save,
        read_only=read_only,
        create=not read_only,
        cleanup_tmp_directories=not read_only,
    )
    return ocp.CheckpointManager(
        Path(directory).absolute(), options=options, item_handlers=_handlers()
    )


def save(
    mngr: ocp.CheckpointManager,
    step: int,
    state: dict[str, Any],
    data_state: dict,
    meta: dict,
) -> None:
    """Starts saving `state` {"params", "opt_state", "step"} and the iterator state at `step`."""
    mngr.save(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(state["params"]),
            opt_state=ocp.args.StandardSave(state["opt_state"]),
            train=ocp.args.StandardSave({"step": state["step"]}),
            data=grain.checkpoint.CheckpointSave(IteratorState(data_state)),
            meta=ocp.args.JsonSave({**meta, "step": int(step)}),
        ),
        force=True,
    )


def keep_copy(mngr: ocp.CheckpointManager, step: int, folder: Path) -> Path:
    """Waits for the save of `step` and copies it to folder/<step> (through a temporary folder and
    a rename, so a copy that exists is whole); an existing copy is kept. Returns the copy."""
    mngr.wait_until_finished()
    out = Path(folder) / str(step)
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{step}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(Path(mngr.directory) / str(step), tmp)
    tmp.rename(out)
    return out


def _abstract(tree):
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)),
        tree,
    )


def _stacked(tree) -> bool | None:
    """Whether `tree`'s blocks are stacked over the layers (True: `scan_layers`), one entry per
    block (False), or it holds no blocks (None)."""
    for path, _ in jax.tree_util.tree_leaves_with_path(tree):
        if any(getattr(k, "key", None) == "blocks" for k in path):
            return layers.is_stacked(path)
    return None


def _as_stored(mngr: ocp.CheckpointManager, step: int, like: dict) -> tuple[dict, bool | None]:
    """`like` (trees of arrays or ShapeDtypeStructs, by item name) in the block layout of the
    checkpoint's parameters, and the layout to convert the restored trees back to (None: same)."""
    stored = _stacked(mngr.item_metadata(step)["params"] or {})
    wanted = _stacked(like["params"])
    if stored is None or wanted is None or stored == wanted:
        return like, None
    return {k: layers.blocks_layout(_abstract(v), stored) for k, v in like.items()}, wanted


def _relayout(restored, like, stacked: bool):
    """Restored trees into the layout (and onto the shardings) of `like`."""
    shardings = jax.tree.map(lambda x: getattr(x, "sharding", None), like)
    # one program for the whole tree, written straight into the target layout
    return jax.jit(lambda t: layers.blocks_layout(t, stacked), out_shardings=shardings)(restored)


def check_params(mngr: ocp.CheckpointManager, step: int, like_params) -> None:
    """Raises CheckpointMismatch naming the first parameter whose path or shape differs from
    `like_params` (arrays or ShapeDtypeStructs of the config's model)."""
    stored = mngr.item_metadata(step)["params"]
    if stored is None:
        raise CheckpointMismatch(f"{mngr.directory}/{step}: no parameters in this checkpoint")
    want = {
        jax.tree_util.keystr(k): v.shape
        for k, v in jax.tree_util.tree_leaves_with_path(like_params)
    }
    have = {
        jax.tree_util.keystr(k): tuple(v.shape)
        for k, v in jax.tree_util.tree_leaves_with_path(stored)
    }
    for name in sorted(set(want) | set(have)):
        if name not in have:
            raise CheckpointMismatch(
                f"{mngr.directory}/{step}: parameter {name} {want[name]} of the config is not in the checkpoint"
            )
        if name not in want:
            raise CheckpointMismatch(
                f"{mngr.directory}/{step}: checkpoint parameter {name} {have[name]} is not in the config's model"
            )
        if tuple(want[name]) != have[name]:
            raise CheckpointMismatch(
                f"{mngr.directory}/{step}: parameter {name} has shape {have[name]} in the checkpoint, {tuple(want[name])} in the config"
            )


def restore(
    mngr: ocp.CheckpointManager, step: int, like_state: dict[str, Any]
) -> tuple[dict[str, Any], dict, dict]:
    """(state, iterator state, meta) of checkpoint `step`, with the arrays laid out like
    `like_state` (shapes, dtypes and shardings: the current mesh's). A checkpoint of the other
    block layout (`model.scan_layers` changed) restores converted into `like_state`'s."""
    try:
        trees = {"params": like_state["params"], "opt_state": like_state["opt_state"]}
        stored_like, convert_to = _as_stored(mngr, step, trees)
        check_params(mngr, step, stored_like["params"])
        train_like = {"step": like_state["step"]}
        stored = mngr.item_metadata(step)["train"]
        if stored is not None and "rng" in stored:  # an older checkpoint's unused key
            train_like["rng"] = jax.ShapeDtypeStruct(
                tuple(stored["rng"].shape),
                stored["rng"].dtype,
                sharding=like_state["step"].sharding,
            )
        r = mngr.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(_abstract(stored_like["params"])),
                opt_state=ocp.args.StandardRestore(_abstract(stored_like["opt_state"])),
                train=ocp.args.StandardRestore(_abstract(train_like)),
                data=grain.checkpoint.CheckpointRestore(IteratorState()),
                meta=ocp.args.JsonRestore(),
            ),
        )
    except CheckpointMismatch:
        raise
    except Exception as e:  # tensorstore / json / grain errors of a damaged checkpoint
        raise _unreadable(mngr, step, e) from e
    restored = {"params": r["params"], "opt_state": r["opt_state"]}
    if convert_to is not None:
        restored = _relayout(restored, trees, convert_to)
    state = {**restored, "step": r["train"]["step"]}
    return state, r["data"].state, r["meta"]


def restore_params(mngr: ocp.CheckpointManager, step: int, like_params) -> tuple[Any, dict]:
    """Only the parameters (and meta) of checkpoint `step`, laid out like `like_params` (in its
    block layout too, as `restore`)."""
    try:
        stored_like, convert_to = _as_stored(mngr, step, {"params": like_params})
        check_params(mngr, step, stored_like["params"])
        r = mngr.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(_abstract(stored_like["params"])),
                meta=ocp.args.JsonRestore(),
            ),
        )
    except CheckpointMismatch:
        raise
    except Exception as e:
        raise _unreadable(mngr, step, e) from e
    if convert_to is not None:
        return _relayout(r["params"], like_params, convert_to), r["meta"]
    return r["params"], r["meta"]
