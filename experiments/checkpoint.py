"""Checkpoints of the whole LoopState with orbax: atomic, the last few kept, exactly restorable.

The state is copied to host numpy first (with its leading device axis), so a checkpoint does not
depend on the device layout it came from and restores bit for bit. PRNG key arrays are stored as
their raw key data and re-wrapped on restore. Saving is synchronous: the caller checks an epoch's
metrics for NaN before saving, and a half-written checkpoint never replaces a good one (orbax
writes to a temporary directory and renames it when complete). In a multi-process run each
process's rows go into one global array per leaf (`_global`), so every process writes and
restores its own envs, replay and keys.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
import orbax.checkpoint as ocp


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_host(tree):
    """Numpy copy of a pytree of (possibly pmapped) arrays; PRNG keys become their key data.

    Empty arrays (mjx.Data has some, e.g. `act` of a model without activations) become a one-element
    placeholder, because orbax refuses zero-size arrays; `like` restores them from the template.
    """
    tree = jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)
    host = jax.tree.map(np.asarray, jax.device_get(tree))
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if x.size == 0 else x, host)


def _global(tree):
    """In a multi-process run, each leaf of a `to_host` tree (this process's [local devices, ...]
    numpy) as one jax.Array over every process's devices, split on that leading axis: orbax
    writes a numpy leaf from process 0 alone, so every process would restore process 0's envs,
    replay and keys. Leaves without the device axis (the placeholders of empty arrays, the same
    on every process) stay numpy. One process: the tree as it is."""
    if jax.process_count() == 1:
        return tree
    local = jax.local_device_count()
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("devices",))
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))

    def put(x):
        if np.ndim(x) == 0 or np.shape(x)[0] != local:
            return x
        return jax.make_array_from_process_local_data(split, np.asarray(x))

    return jax.tree.map(put, tree)


def _local(tree):
    """`_global`'s inverse: this process's rows of each global leaf, as numpy."""

    def take(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return np.asarray(x)
        shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
        return np.concatenate([np.asarray(s.data) for s in shards], axis=0)

    return jax.tree.map(take, tree)


class StateMismatch(ValueError):
    """A saved state's arrays do not have the shapes of the state it is restored into."""


class TreeMismatch(StateMismatch):
    """A saved state has other fields or keys than the state it is restored into."""


class CheckpointUnreadable(RuntimeError):
    """A checkpoint's files are missing or damaged (not a state of another shape)."""


def like(host_tree, template):
    """Put a host tree restored by `to_host` back where `template` lives (same shardings, keys)."""

    def put(value, ref):
        if ref.size == 0:
            return ref
        if _is_key(ref):
            value = jax.random.wrap_key_data(value, impl=jax.random.key_impl(ref))
            return jax.device_put(value, ref.sharding)
        return jax.device_put(np.asarray(value, ref.dtype), ref.sharding)

    return jax.tree.map(put, host_tree, template)


def _check_shapes(restored, host_template) -> None:
    """StateMismatch naming the arrays whose saved shape differs from the template's: orbax
    restores an array at its saved shape whatever the template says."""
    wrong = []

    def check(path, value, ref):
        if np.shape(value) != np.shape(ref):
            wrong.append(f"{jax.tree_util.keystr(path)}: saved {np.shape(value)}, here {ref.shape}")

    jax.tree_util.tree_map_with_path(check, restored, host_template)
    if wrong:
        more = f" (and {len(wrong) - 3} more)" if len(wrong) > 3 else ""
        raise StateMismatch(
            f"{len(wrong)} saved array(s) differ in shape: " + "; ".join(wrong[:3]) + more
        )


class Checkpointer:
    """`<logdir>/checkpoints/<step>/{state,meta}`: LoopState arrays plus a JSON of host counters."""

    def __init__(self, directory: str, keep: int | None):
        # orbax fails only at wait_until_finished() on a relative path (design.md §7).
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        """The env step of the newest complete checkpoint, or None."""
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        """Every env step with a checkpoint, ascending."""
        return sorted(self.manager.all_steps())

    def save(self, step: int, state, meta: dict) -> None:
        """Write `state` (any pytree) and `meta` (JSON-able) at `step`, and wait until on disk."""
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(_global(to_host(state))), meta=ocp.args.JsonSave(meta)
        )
        self.manager.save(step, args=args, force=True)
        self.manager.wait_until_finished()

    def restore(self, step: int, template, optional: tuple[str, ...] = ()):
        """(state shaped and placed like `template`, meta dict) from the checkpoint at `step`.

        `optional` names fields of a dataclass `template` (e.g. `LoopState.foresight`, which
        only scores the shield's predictions) that a checkpoint written before they existed may
        lack: such a checkpoint restores with those fields as the template has them, and
        `meta["fresh_fields"]` lists them. Raises StateMismatch if the saved arrays or their tree
        differ from the template's in anything else.
        """
        try:
            return self._restore(step, template)
        except TreeMismatch:  # a shape mismatch of the same tree is not about optional fields
            present = [f for f in optional if getattr(template, f, None) is not None]
            if not present:
                raise
        # A checkpoint from before the optional fields: restore the rest (a StateMismatch from
        # here names what else differs).
        state, meta = self._restore(step, template, drop=present)
        meta["fresh_fields"] = present
        return state, meta

    def _restore(self, step: int, template, drop: list[str] | tuple[str, ...] = ()):
        """`restore` of every array but those under the dataclass fields `drop`, which keep the
        template's values."""
        host_template = to_host(template)
        item = host_template
        if drop:  # orbax matches trees by their keys: a dict of the other fields
            item = {
                f.name: getattr(host_template, f.name)
                for f in dataclasses.fields(host_template)
                if f.name not in drop
            }
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(_global(item)), meta=ocp.args.JsonRestore()
        )
        try:
            restored = self.manager.restore(step, args=args)
        except ValueError as err:
            message = str(err)
            if "tree structures do not match" in message:  # orbax: a field added or missing
                raise TreeMismatch(message.split("\nIf this mismatch")[0]) from None
            raise self._unreadable(step, message) from None  # e.g. tensorstore's DATA_LOSS
        except OSError as err:  # e.g. a file of the checkpoint missing
            raise self._unreadable(step, str(err)) from None
        state = _local(restored.state)
        _check_shapes(state, item)
        host = dataclasses.replace(host_template, **state) if drop else state
        return like(host, template), dict(restored.meta)

    def _unreadable(self, step: int, message: str) -> CheckpointUnreadable:
        first = message.strip().splitlines()[0] if message.strip() else "no detail"
        first = first.split(" [tensorstore_spec")[0]
        if len(first) > 300:
            first = first[:300] + " ..."
        return CheckpointUnreadable(
            f"the checkpoint at env step {step} in {self.directory} cannot be read, its files "
            f"are missing or damaged ({first})"
        )

    def close(self) -> None:
        """Finish pending writes and release the manager."""
        self.manager.wait_until_finished()
        self.manager.close()
