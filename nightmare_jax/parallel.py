"""`pmap` that keeps zero-size arrays out of the mapped program.

jax 0.11.2's pmap segfaults on the CPU backend with several (fake) devices when a call mixes
zero-size and non-empty arrays, even for the identity: `jax.pmap(lambda x: x)([ones((2, 3)),
zeros((2, 0))])` under `--xla_force_host_platform_device_count=2` crashes the process. MJX `Data`
always carries zero-size fields (`act`, `history`, `mocap_pos`, ... for models without them), so
every pmapped function over env state hit it. This wrapper passes only the non-empty leaves
through pmap and rebuilds the empty ones on both sides (they hold no numbers, only a shape).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _is_empty(x: Any) -> bool:
    return hasattr(x, "shape") and np.prod(x.shape, dtype=np.int64) == 0


def _split(tree: Any, device_axis: bool = True):
    """(non-empty leaves, (treedef, {index: (per-device shape, dtype)})); `device_axis`: the
    leaves carry a leading device axis (outside the mapped function) that the shape leaves out."""
    leaves, treedef = jax.tree.flatten(tree)
    skip = 1 if device_axis else 0
    empty = {i: (tuple(x.shape[skip:]), x.dtype) for i, x in enumerate(leaves) if _is_empty(x)}
    full = [x for i, x in enumerate(leaves) if i not in empty]
    return full, (treedef, tuple(sorted(empty.items())))


def _join(full: Sequence[Any], layout, zeros: Callable) -> Any:
    treedef, empty = layout
    empty = dict(empty)
    it = iter(full)
    leaves = [zeros(*empty[i]) if i in empty else next(it) for i in range(treedef.num_leaves)]
    return treedef.unflatten(leaves)


def abstract(tree: Any) -> Any:
    """`tree` with every array as a `jax.ShapeDtypeStruct` of its shape, dtype and sharding: what
    `pmap(...).precompile` needs, taken before the arrays are donated."""
    return jax.tree.map(
        lambda x: (
            jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None))
            if hasattr(x, "shape")
            else x
        ),
        tree,
    )


def pmap(fn: Callable, axis_name: str, donate_argnums: int | tuple[int, ...] = ()) -> Callable:
    """Like `jax.pmap(fn, axis_name=..., donate_argnums=...)` for positional pytree arguments."""
    donate = (donate_argnums,) if isinstance(donate_argnums, int) else tuple(donate_argnums)
    compiled: dict = {}
    lock = threading.Lock()  # `precompile` may run in another thread than the calls

    def mapped_for(args):
        parts = [_split(a) for a in args]
        fulls = [p[0] for p in parts]
        layouts = tuple(p[1] for p in parts)
        with lock:
            if layouts not in compiled:
                out_layout: list = []

                def inner(*full_args):
                    inner_args = [
                        _join(f, lay, jnp.zeros) for f, lay in zip(full_args, layouts, strict=True)
                    ]
                    out_full, layout = _split(fn(*inner_args), device_axis=False)
                    out_layout[:] = [layout]
                    return out_full

                mapped = jax.pmap(inner, axis_name=axis_name, donate_argnums=donate)
                compiled[layouts] = (mapped, out_layout)
        return fulls, compiled[layouts]

    def call(*args):
        fulls, (mapped, out_layout) = mapped_for(args)
        num_devices = next((len(x) for f in fulls for x in f), jax.local_device_count())
        out_full = mapped(*fulls)
        return _join(out_full, out_layout[0], lambda s, d: np.zeros((num_devices,) + s, d))

    def precompile(*args) -> None:
        """Compile for arguments like `args` (arrays: only their shapes, dtypes and shardings are
        read, nothing is donated) without running: a later call with arguments of that shape and
        sharding runs the same executable. For a program first needed mid-run (e.g. a late
        training stage), compiled in a thread while others run."""
        fulls, (mapped, _) = mapped_for(args)
        mapped.lower(*abstract(fulls)).compile()

    call.precompile = precompile
    return call


def start_distributed(environ: dict | None = None) -> None:
    """`jax.distributed.initialize()` for a multi-process run (`distributed=true`), once, and
    before anything starts JAX's backend (it refuses to run after).

    JAX reads the coordinator from `JAX_COORDINATOR_ADDRESS` but not the process count and id,
    which it only finds by itself on clusters it knows (SLURM, Cloud TPU, ...); they are taken
    here from `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID` where set. CPU processes exchange their
    collectives through gloo (JAX's CPU backend has none across processes without it); the
    setting does not touch GPU or TPU backends."""
    if getattr(jax.distributed, "is_initialized", lambda: False)():
        return
    environ = os.environ if environ is None else environ
    kwargs = {}
    for key, name in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        if environ.get(name, "") != "":
            try:
                kwargs[key] = int(environ[name])
            except ValueError:
                raise ValueError(f"{name}={environ[name]!r} is not an integer") from None
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError):  # a JAX without the option: GPU/TPU runs need none
        pass
    jax.distributed.initialize(**kwargs)
