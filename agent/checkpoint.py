"""Reading checkpoint files that cannot run code: tensors and plain data only.

A ``.pt`` file is a pickle, and ``torch.load(..., weights_only=False)`` runs whatever the pickle
says (open a file, start a process) before anything can check it is a policy. Policies are files
people download and share, so every checkpoint bwexplore reads (policies, ``--init``, a run's
``ckpt.pt``) goes through ``read_checkpoint``: ``weights_only=True``, PyTorch's restricted
unpickler (tensors, dicts, lists, strings, numbers), and any file that asks for more is refused in
one line before any of it is built. bwexplore's own files hold nothing more (and NumPy numbers and
arrays, which the allow-list below rebuilds as data: a run's saved scores are NumPy floats), so
nothing needs converting.
"""

from __future__ import annotations

from pathlib import Path


class CheckpointError(ValueError):
    """A checkpoint file that is missing or not a policy checkpoint."""


def _numpy_data_globals() -> list:
    """The constructors NumPy's pickles of numbers and arrays call: data in, data out, no code."""
    import numpy as np

    out = [np.dtype, np.ndarray]
    for mod in ("numpy._core.multiarray", "numpy.core.multiarray"):
        try:
            m = __import__(mod, fromlist=["scalar", "_reconstruct"])
        except ImportError:
            continue
        out += [m.scalar, m._reconstruct]
    out += [type(np.dtype(t)) for t in ("f8", "f4", "f2", "i8", "i4", "i2", "i1", "u8", "u4", "u2", "u1", "?")]
    return out


def read_checkpoint(path: str | Path, what: str = "policy checkpoint") -> dict:
    """The dict saved in ``path``, read with the tensors-only loader (a one-line CheckpointError
    for a missing, damaged, foreign or code-carrying file)."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no {what} there")
    try:
        with torch.serialization.safe_globals(_numpy_data_globals()):
            blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        asks = [ln.strip() for ln in text.splitlines() if "global" in ln.lower()]  # the restricted unpickler's refusal
        if not asks:  # not a pickle of anything: random bytes, a truncated file
            raise CheckpointError(f"{path}: not a bwexplore {what} (not a readable checkpoint file)") from None
        raise CheckpointError(f"{path}: refused: this {what} holds more than tensors and plain data, which could "
                              f"run code on loading ({asks[0][:160]}); only load files you trust with other tools") from None
    except Exception as exc:  # noqa: BLE001 -- zip, EOF, runtime errors: a damaged or foreign file
        raise CheckpointError(f"{path}: not a bwexplore {what} ({type(exc).__name__}: {str(exc)[:160]})") from None
    if not isinstance(blob, dict):
        raise CheckpointError(f"{path}: not a bwexplore {what} (it holds a {type(blob).__name__}, not a dict)")
    return blob


def save_whole(obj, path: str | Path) -> Path:
    """``torch.save(obj, path)`` written whole or not at all: to a temporary file beside it, then
    renamed over it (atomic on one file system), so a run killed while writing leaves the previous
    file, never half of a new one, and resumes from it. Every file bwexplore's training writes
    (checkpoints, data shards, policies) goes through here."""
    import torch

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)
    return path


def save_policy(path: str | Path, policy: dict, net_config: dict, trained: dict) -> Path:
    """The one writer of a policy file: ``{"policy": state dict, "net_config": ..., "trained": what
    made it}``, tensors and plain data only (so ``read_checkpoint`` reads it back), written whole."""
    return save_whole({"policy": policy, "net_config": net_config, "trained": trained}, path)
