"""Files of a training run: atomic JSON, the resumable state npz, and the curves PNG.

The resume state is one npz (no pickled objects) holding the flattened parameter and
optimizer trees (``p/<i>``, ``o/<i>`` in ``jax.tree.leaves`` order), the number of finished
epochs and the per-epoch history; it is written last in an epoch, to a temporary name that is
then renamed, so a killed run resumes from the last complete epoch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from cavr_jax.atomic import write_atomic, write_json_atomic

STATE_DIR = "state"
STATE_FILE = "train_state.npz"
HISTORY_KEYS = ("loss", "test_auc", "test_accuracy", "test_threshold", "train_seconds")


class RunError(ValueError):
    """A run folder cannot be used as asked; the message is one sentence."""


def write_json(path: Path, data: Any) -> None:
    """Writes ``data`` as indented JSON, atomically (``cavr_jax.atomic``)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, data)


def save_state(run_dir: Path, params, opt_state, epoch: int, history: dict) -> None:
    """Writes the resume state of ``run_dir`` after ``epoch`` finished epochs."""
    arrays = {"epoch": np.int64(epoch)}
    arrays.update({f"p/{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(params))})
    arrays.update({f"o/{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(opt_state))})
    arrays.update({f"h/{k}": np.asarray(history[k], np.float64) for k in HISTORY_KEYS})
    (run_dir / STATE_DIR).mkdir(parents=True, exist_ok=True)
    write_atomic(run_dir / STATE_DIR / STATE_FILE, lambda f: np.savez(f, **arrays))


def load_state(run_dir: Path, params_like, opt_like):
    """Restores ``(params, opt_state, epoch, history)``, or None when there is no state.

    Args:
      run_dir: the run folder.
      params_like, opt_like: trees of the fresh run, giving structure, shapes and dtypes.

    Raises:
      RunError: one sentence, when the state file is damaged or does not fit the trees.
    """
    path = run_dir / STATE_DIR / STATE_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as err:
        raise RunError(f"The resume state {path} is damaged ({type(err).__name__}); "
                         "delete it to start the run again.") from None

    def restore(prefix, like):
        leaves, treedef = jax.tree.flatten(like)
        found = [data.get(f"{prefix}/{i}") for i in range(len(leaves))]
        extra = f"{prefix}/{len(leaves)}" in data
        if extra or any(f is None or f.shape != np.shape(x) for f, x in zip(found, leaves)):
            raise RunError(f"The resume state {path} does not fit this network; "
                             "use a new --out folder.")
        return jax.tree.unflatten(
            treedef, [np.asarray(f, np.asarray(x).dtype) for f, x in zip(found, leaves)])

    params, opt_state = restore("p", params_like), restore("o", opt_like)
    history = {k: [float(v) for v in data[f"h/{k}"]] for k in HISTORY_KEYS}
    return params, opt_state, int(data["epoch"]), history


def plot_curves(path: Path, history: dict, title: str) -> None:
    """Loss and test AUC / accuracy per epoch into a PNG (Agg backend), atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = np.arange(1, len(history["loss"]) + 1)
    fig, (ax_loss, ax_test) = plt.subplots(1, 2, figsize=(9, 3.4))
    ax_loss.plot(epochs, history["loss"], marker="o")
    ax_loss.set(xlabel="epoch", ylabel="train loss", title="contrastive loss")
    auc = np.asarray(history["test_auc"], float)
    acc = np.asarray(history["test_accuracy"], float)
    ax_test.plot(epochs, auc, marker="o", label="ROC AUC")
    ax_test.plot(epochs, acc, marker="s", label="accuracy (best threshold)")
    ax_test.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax_test.set(xlabel="epoch", ylim=(0.4, 1.0), title="test pairs")
    ax_test.legend(loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)
