"""Where evaluation gets its episodes: a dataset folder, or generated once into a cache."""

from __future__ import annotations

import json
import os

from tqdm import tqdm

from envs import dataset as ds
from eval.jobs.files import cache_dir, temp_name, write_bytes_atomic


def write_dataset(out_dir: str, arrays: dict, manifest: dict) -> dict:
    """Writes a dataset folder (`envs.dataset.dataset_files`), each file atomically; returns
    the manifest as written (with the npz's SHA-256)."""
    files = ds.dataset_files(arrays, manifest)
    _write_files(out_dir, files)
    return json.loads(dict(files)["manifest.json"])


def _write_files(out_dir: str, files) -> None:
    os.makedirs(out_dir, exist_ok=True)
    for name, payload in files:
        write_bytes_atomic(os.path.join(out_dir, name), payload)


def check_writable(folder: str) -> None:
    """Fails early (OSError) when `folder` cannot be created or written."""
    os.makedirs(folder, exist_ok=True)
    probe = temp_name(os.path.join(folder, ".cavr-write-probe"))
    with open(probe, "w") as fh:
        fh.write("")
    os.remove(probe)


def generate_with_progress(family, split, episodes, seed, workers=None, physics="c",
                           level="standard"):
    n = ds.check_request(family, split, episodes)
    name = family + ("" if level == "standard" else f"/{level}")
    with tqdm(total=n, desc=f"generate {name}/{split}", unit="ep", leave=False) as bar:
        return ds.generate(family, split, episodes, seed, workers=workers, progress=bar.update,
                           physics=physics, level=level)


def get_dataset(family, split, episodes, seed, data=None, level="standard"):
    """(arrays, manifest) from `data` if given (its level must be `level`), else from the
    cache (generating it once)."""
    if data:
        arrays, manifest = ds.load(data)
        if episodes is not None and episodes > manifest["num_episodes"]:
            raise ds.DatasetError(f"--episodes {episodes} exceeds the {manifest['num_episodes']} "
                                  f"episodes in '{data}'.")
        if manifest["level"] != level:
            raise ds.DatasetError(f"--data '{data}' holds a dataset of level "
                                  f"{manifest['level']}, not {level}; pass --level "
                                  f"{manifest['level']}.")
        return arrays, manifest
    n = ds.check_request(family, split, episodes)
    tag = "" if level == "standard" else f"-{level}"
    folder = os.path.join(cache_dir(),
                          f"{family}{tag}-{split}-seed{seed}-n{n}-v{ds.GENERATOR_VERSION}")
    if os.path.exists(os.path.join(folder, "manifest.json")):
        try:
            return ds.load(folder)
        except ds.DatasetError:
            pass  # stale or damaged cache entry: regenerate it
    arrays, manifest = generate_with_progress(family, split, n, seed, level=level)
    files = ds.dataset_files(arrays, manifest)  # the npz serialised once, hashed in its manifest
    try:
        _write_files(folder, files)
    except OSError:
        pass  # a read-only cache is not an error
    return arrays, json.loads(dict(files)["manifest.json"])
