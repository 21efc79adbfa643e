"""A trained run's agent, small enough to carry off a GPU machine and study on a CPU.

    python -m experiments.export_params RUN_DIR OUT_DIR [--step N] [--drop PART,...]
                                        [--chunk-mib 15]

A paper-scale run's checkpoint holds its replay buffer (≈ 6 GB at 500k agent steps of 64×64
pixels) and every optimiser's moments, so it never leaves the machine that trained it. This writes
what the diagnostics need from one checkpoint (default: the latest) into OUT_DIR:
- `config.yaml`: the run's;
- `params-000.npz`, `params-001.npz`, ...: every array of device 0's agent (each network's
  `params`, the critics' `slow_params`, the Lagrange multiplier, the return normaliser, the
  update count) but the optimiser states and the parts `--drop` names. The default drops
  `world_model.params.decoder` (7.0 M of the world model's 16.9 M parameters at the default
  preset; no eval or probe decodes images) and the critics' fast `params` (the actors and
  `probe_safety` read their slow copies, which are kept); `--drop none` keeps every part. Each
  file holds at most `--chunk-mib` MiB of arrays (default 15: the device tool brings back files
  of 16 MiB at most, 64 MiB in all);
- `export.json`: the source run, env step, what was dropped, each array's file, shape and
  dtype, and each file's SHA-256.

At the default preset the default export is 15.4 M float32 numbers (58.7 MiB) in four files.
`experiments.diagnose.load` reads an export directory as it reads a run directory, so
`compare_modes`, `probe_safety` and the other tools that evaluate a checkpoint run on OUT_DIR
(the dropped parts and the optimiser states start fresh from the run's seed; the replay buffer
is empty, so `diagnose` and `probe_actor`, which sample it, refuse an export). The arrays are
the checkpoint's, bit for bit (float32 as trained). On the same backend an export's evals equal
the run's own; on another (a GPU run studied on a CPU) they differ as any GPU and CPU run of
one program do, by float rounding that can grow over an episode.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil

import jax
import numpy as np

from experiments import checkpoint as checkpoint_lib
from experiments import train as train_lib

EXPORT_FILE = "export.json"
FORMAT = 1
DEFAULT_DROP = ("world_model.params.decoder", "reward_critic.params", "cost_critic.params")
DEFAULT_CHUNK_MIB = 15.0


def is_export(path: str) -> bool:
    """Whether `path` is an export directory (it has an export.json)."""
    return os.path.isfile(os.path.join(path, EXPORT_FILE))


def _name(path) -> str:
    """A pytree key path as a dotted name: world_model.params.core.Dense_0.kernel."""
    return jax.tree_util.keystr(path, simple=True, separator=".")


def _matches(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def exported_arrays(agent_state, drop=DEFAULT_DROP) -> dict[str, np.ndarray]:
    """{dotted name: array} of one device's AgentState: every leaf but the optimiser states and
    the parts `drop` names (dotted prefixes). A prefix that names nothing is an error."""
    leaves = jax.tree_util.tree_flatten_with_path(agent_state)[0]
    names = {_name(path): leaf for path, leaf in leaves}
    for prefix in drop:
        if not any(_matches(name, prefix) for name in names):
            tops = sorted({".".join(n.split(".")[:3]) for n in names if ".opt_state" not in n})
            raise ValueError(
                f"export_params: --drop {prefix!r} names no array of the agent; its parts are "
                f"dotted names such as {', '.join(tops[:12])}, ..."
            )
    return {
        name: np.asarray(jax.device_get(leaf))
        for name, leaf in names.items()
        if ".opt_state" not in f".{name}" and not any(_matches(name, p) for p in drop)
    }


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write(arrays: dict, out_dir: str, info: dict, chunk_mib: float = DEFAULT_CHUNK_MIB) -> dict:
    """Pack `arrays` into npz files of at most `chunk_mib` MiB of arrays each and write
    export.json with `info`; returns the manifest. An array larger than a chunk is an error."""
    limit = int(chunk_mib * 2**20)
    chunks: list[list[str]] = []
    sizes: list[int] = []
    # First fit, largest first: few files (the device tool brings back at most 8 a call).
    for name in sorted(arrays, key=lambda n: (-arrays[n].nbytes, n)):
        nbytes = arrays[name].nbytes
        if nbytes > limit:
            raise ValueError(
                f"export_params: {name} alone is {nbytes / 2**20:.1f} MiB, over --chunk-mib "
                f"{chunk_mib:g}: raise --chunk-mib or --drop the part that holds it"
            )
        index = next((i for i, size in enumerate(sizes) if size + nbytes <= limit), len(sizes))
        if index == len(sizes):
            chunks.append([])
            sizes.append(0)
        chunks[index].append(name)
        sizes[index] += nbytes
    chunks = [sorted(names) for names in chunks] or [[]]
    os.makedirs(out_dir, exist_ok=True)
    manifest = dict(info, format=FORMAT, files={}, arrays={})
    for index, names in enumerate(chunks):
        file = f"params-{index:03d}.npz"
        keys = {f"a{i}": arrays[name] for i, name in enumerate(names)}
        np.savez_compressed(os.path.join(out_dir, file), **keys)
        manifest["files"][file] = _sha256(os.path.join(out_dir, file))
        for i, name in enumerate(names):
            value = arrays[name]
            manifest["arrays"][name] = dict(
                file=file, key=f"a{i}", shape=list(value.shape), dtype=str(value.dtype)
            )
    with open(os.path.join(out_dir, EXPORT_FILE), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest


def _read(export_dir: str) -> dict:
    """export.json as written, of this code's format; raises SystemExit with the problem."""
    path = os.path.join(export_dir, EXPORT_FILE)
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (OSError, json.JSONDecodeError) as error:
        raise SystemExit(f"export_params: cannot read {path}: {error}") from None
    if manifest.get("format") != FORMAT:
        raise SystemExit(
            f"export_params: {path} has format {manifest.get('format')!r}; this code reads {FORMAT}"
        )
    return manifest


def drops(export_dir: str, part: str) -> bool:
    """Whether the export left out `part` (a dotted prefix, e.g. world_model.params.decoder),
    whole or in part: a dropped prefix at, above or under it. Reads export.json alone (its
    files are checked by read_manifest)."""
    return any(_matches(part, p) or _matches(p, part) for p in _read(export_dir)["dropped"])


def read_manifest(export_dir: str) -> dict:
    """export.json, with every file it names present and matching its SHA-256 (a file cut short
    in a transfer is named); raises SystemExit with the problem."""
    manifest = _read(export_dir)
    for file, digest in manifest["files"].items():
        full = os.path.join(export_dir, file)
        if not os.path.isfile(full):
            raise SystemExit(f"export_params: {export_dir} lacks {file}, which {EXPORT_FILE} names")
        if _sha256(full) != digest:
            raise SystemExit(
                f"export_params: {full} does not match its SHA-256 in {EXPORT_FILE} "
                "(cut short or changed since the export)"
            )
    return manifest


def apply(export_dir: str, manifest: dict, agent_state):
    """`agent_state` (leading device axis, as `Run.init_state` builds it) with every exported
    array in place of its own on every device; the rest (dropped parts, optimiser states) kept.
    An exported array the state lacks, or of another shape or dtype, is an error naming it."""
    arrays = {}
    for file in manifest["files"]:
        with np.load(os.path.join(export_dir, file)) as data:
            for name, entry in manifest["arrays"].items():
                if entry["file"] == file:
                    arrays[name] = data[entry["key"]]
    paths, treedef = jax.tree_util.tree_flatten_with_path(agent_state)
    names = [_name(path) for path, _ in paths]
    missing = sorted(set(arrays) - set(names))
    if missing:
        raise SystemExit(
            f"export_params: the agent this code builds has no {', '.join(missing[:5])} "
            f"({len(missing)} exported arrays in all): exported by another version?"
        )
    leaves = []
    for name, (_, leaf) in zip(names, paths, strict=True):
        if name not in arrays:
            leaves.append(np.asarray(leaf))
            continue
        value = arrays[name]
        if tuple(value.shape) != tuple(leaf.shape[1:]) or value.dtype != leaf.dtype:
            raise SystemExit(
                f"export_params: {name} is {value.dtype}{list(value.shape)} in the export but "
                f"{leaf.dtype}{list(leaf.shape[1:])} in the agent this config builds"
            )
        leaves.append(np.broadcast_to(value, leaf.shape))
    # Placed as a checkpoint restore places its arrays (the template's shardings), so what
    # follows runs as it does on a restored state.
    return checkpoint_lib.like(jax.tree_util.tree_unflatten(treedef, leaves), agent_state)


def export(
    run_dir: str,
    out_dir: str,
    step: int | None = None,
    drop=DEFAULT_DROP,
    chunk_mib: float = DEFAULT_CHUNK_MIB,
) -> dict:
    """Export one checkpoint of `run_dir` to `out_dir` (see the module docstring); the manifest."""
    from experiments.diagnose import load

    if os.path.abspath(out_dir) == os.path.abspath(run_dir):
        raise SystemExit("export_params: OUT_DIR must not be the run directory itself")
    if os.path.exists(out_dir) and os.listdir(out_dir):
        raise SystemExit(f"export_params: {out_dir} exists and is not empty")
    cfg, _, state, step = load(run_dir, step)
    agent_state = jax.tree.map(lambda x: x[0], state.agent_state)
    return write_agent(agent_state, cfg, step, out_dir, run_dir, drop, chunk_mib)


def write_agent(
    agent_state,
    cfg,
    step: int,
    out_dir: str,
    source: str,
    drop=DEFAULT_DROP,
    chunk_mib: float = DEFAULT_CHUNK_MIB,
) -> dict:
    """One device's AgentState (no device axis) of the run `cfg` at env step `step`, exported to
    `out_dir` with the run's config.yaml (`source`: its run directory); the manifest. Shared by
    this CLI (from a checkpoint) and training's `export=true` (the final state in memory)."""
    arrays = exported_arrays(agent_state, drop)
    info = dict(
        source=os.path.abspath(source),
        env_step=int(step),
        env=cfg.env.name,
        seed=cfg.seed,
        dropped=list(drop),
        backend=jax.default_backend(),
        device=jax.devices()[0].device_kind,
    )
    manifest = write(arrays, out_dir, info, chunk_mib)  # (writes nothing if a chunk is too small)
    shutil.copy(os.path.join(source, train_lib.CONFIG_FILE), out_dir)
    return manifest


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("out_dir")
    parser.add_argument("--step", type=int, default=None, help="env step (default: latest)")
    parser.add_argument(
        "--drop",
        default=",".join(DEFAULT_DROP),
        help="comma-separated dotted parts to leave out ('none': keep every part)",
    )
    parser.add_argument("--chunk-mib", type=float, default=DEFAULT_CHUNK_MIB)
    args = parser.parse_args(argv)
    if not args.chunk_mib > 0:
        parser.error(f"--chunk-mib must be > 0, got {args.chunk_mib}")
    drop = () if args.drop.strip() == "none" else tuple(p for p in args.drop.split(",") if p)
    try:
        manifest = export(args.run_dir, args.out_dir, args.step, drop, args.chunk_mib)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    total = sum(os.path.getsize(os.path.join(args.out_dir, f)) for f in manifest["files"])
    count = sum(int(np.prod(a["shape"])) for a in manifest["arrays"].values())
    print(
        f"{args.run_dir} at env step {manifest['env_step']}: {count:,} numbers in "
        f"{len(manifest['arrays'])} arrays, {len(manifest['files'])} file(s), "
        f"{total / 2**20:.1f} MiB -> {args.out_dir}"
    )


if __name__ == "__main__":
    main()
