"""Fused attention on XLA:CPU: `attention_impl="cpu_fused"`, a named option (issue 17).

q [B, T, H, D], k / v [B, S, KH, D] (H a multiple of KH) -> [B, T, H, D], float32, causal or not;
the same function as `jax.nn.dot_product_attention` without a mask or with the causal one.

The forward and the backward are XLA FFI custom calls (`cpu_attention.cc`): a block of 8 query
rows keeps its logits in cache, the backward recomputes them from the saved log-sum-exp, and the
(batch, kv head) pairs run on XLA's intra-op thread pool. They are not bit-equal to XLA's
attention (another summation order and exp); `tests/test_cpu_attention.py` bounds the difference
in values and gradients.

The library is compiled from the shipped source the first time it is used, with the machine's
C++ compiler (`$CXX`, else g++ or c++; `-O3 -march=native`) against jaxlib's FFI headers, into
`$STR2_JAX_CACHE/ffi` (default `~/.cache/str2_jax/ffi`), keyed by the source, the flags, the
jaxlib version and the CPU; `python -m str2_jax.model.cpu_attention` builds it ahead of time.
Under a mesh XLA cannot partition the custom call, so it gathers its inputs onto each device:
the option is for one CPU device.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.machine import cache_root, cpu_name

SOURCE = Path(__file__).with_name("cpu_attention.cc")
FLAGS = (
    "-O3",
    "-march=native",
    "-std=c++17",
    "-shared",
    "-fPIC",
    # vectorised sums and maxima; no finite-math assumption (-ffast-math's)
    "-fno-math-errno",
    "-fno-trapping-math",
    "-fno-signed-zeros",
    "-fassociative-math",
)
_FORWARD, _BACKWARD = "str2_attention_forward", "str2_attention_backward"


class CpuAttentionError(RuntimeError):
    """The fused CPU attention could not be built or loaded (the message says why)."""


def _compiler() -> str:
    for name in (os.environ.get("CXX"), "g++", "c++", "clang++"):
        if name and shutil.which(name):
            return name
    raise CpuAttentionError(
        'attention_impl="cpu_fused" needs a C++ compiler (g++, c++ or clang++ on PATH, or $CXX); '
        "none was found: install one, or use the default attention_impl"
    )


def library_path() -> Path:
    """Where this machine's build of the kernel lives (built or not)."""
    import jaxlib

    key = "\n".join(
        (SOURCE.read_text(), " ".join(FLAGS), jaxlib.__version__, platform.machine(), cpu_name())
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_root() / "ffi" / f"cpu_attention-{digest}.so"


def build(verbose: bool = False) -> Path:
    """Compiles the kernel unless this machine's build exists; returns the library's path. The
    compiler writes a temporary file that is renamed into place, so concurrent builds (test
    workers) never load a half-written library."""
    out = library_path()
    if out.exists():
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    except OSError as e:
        raise CpuAttentionError(
            f"cannot write the kernel's build into {out.parent} ({e.strerror}); set "
            "$STR2_JAX_CACHE to a writable folder"
        ) from e
    os.close(fd)
    command = [_compiler(), *FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
    if verbose:
        print(" ".join(command), file=sys.stderr)
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        Path(tmp).unlink(missing_ok=True)
        raise CpuAttentionError(
            f"building {SOURCE.name} failed ({' '.join(command[:2])} ...):\n{done.stderr[-2000:]}"
        )
    os.replace(tmp, out)
    return out


@functools.cache
def _register() -> None:
    library = ctypes.cdll.LoadLibrary(str(build()))
    for name, symbol in ((_FORWARD, "Str2AttentionForward"), (_BACKWARD, "Str2AttentionBackward")):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(library, symbol)), "cpu")


def _check(q: jax.Array, k: jax.Array, v: jax.Array, causal: bool) -> None:
    (B, T, H, D), (Bk, S, KH, Dk) = q.shape, k.shape
    if v.shape != k.shape or (B, D) != (Bk, Dk) or H % KH:
        raise ValueError(
            f"cpu_fused attention: q {q.shape} and k / v {k.shape} / {v.shape}: need "
            "[B, T, H, D] and [B, S, KH, D] with H a multiple of KH"
        )
    if causal and T != S:
        raise ValueError(f"cpu_fused attention: causal needs as many keys as queries ({T} vs {S})")


def _forward_call(q, k, v, causal: bool):
    B, T, H, _ = q.shape
    return jax.ffi.ffi_call(
        _FORWARD,
        (jax.ShapeDtypeStruct(q.shape, jnp.float32), jax.ShapeDtypeStruct((B, H, T), jnp.float32)),
        vmap_method="sequential",
    )(q, k, v, causal=causal, scale=np.float32(q.shape[-1] ** -0.5))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _attention(q, k, v, causal: bool):
    return _forward_call(q, k, v, causal)[0]


def _attention_fwd(q, k, v, causal: bool):
    out, lse = _forward_call(q, k, v, causal)
    return out, (q, k, v, out, lse)


def _attention_bwd(causal: bool, residuals, d_out):
    q, k, v, out, lse = residuals
    return tuple(
        jax.ffi.ffi_call(
            _BACKWARD,
            tuple(jax.ShapeDtypeStruct(x.shape, jnp.float32) for x in (q, k, v)),
            vmap_method="sequential",
        )(q, k, v, out, lse, d_out, causal=causal, scale=np.float32(q.shape[-1] ** -0.5))
    )


_attention.defvjp(_attention_fwd, _attention_bwd)


def attention(q: jax.Array, k: jax.Array, v: jax.Array, *, causal: bool) -> jax.Array:
    """softmax(q k^T / sqrt(D)) v, causal or not: [B, T, H, D] in q's dtype (computed in float32)."""
    _check(q, k, v, causal)
    if jax.default_backend() != "cpu":
        raise ValueError(
            f'attention_impl="cpu_fused" runs on CPU only, not {jax.default_backend()}: use the '
            'default (None) or "cudnn"'
        )
    _register()
    f32 = [x.astype(jnp.float32) for x in (q, k, v)]
    return _attention(*f32, causal).astype(q.dtype)


if __name__ == "__main__":
    try:
        print(build(verbose=True))
    except CpuAttentionError as e:
        raise SystemExit(f"error: {e}") from None
