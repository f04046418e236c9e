"""Reading the files a user hands the tools: weights and JSON documents, with one clear error each.

Every loader of a user-given file goes through these two, so a missing path, a folder, an empty
file, random bytes or a pickle that would run code all give a ``ValueError`` whose one line names
the file and what is wrong with it (the CLI prints it and exits 2).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path


def _check_file(path, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{what} {p} does not exist")
    if p.is_dir():
        raise ValueError(f"{what} {p} is a folder, not a file")
    if p.stat().st_size == 0:
        raise ValueError(f"{what} {p} is empty")
    return p


def load_torch(path, what: str = "checkpoint", device="cpu"):
    """``torch.load(weights_only=True)``: tensors and plain values only, never code. A file that holds
    anything else is refused as what it is, without repeating torch's advice to load it unsafely."""
    import torch

    p = _check_file(path, what)
    try:
        return torch.load(p, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:
        if "Unsupported global" in str(e) or "GLOBAL" in str(e):  # a pickled object the safe unpickler refuses
            raise ValueError(f"{what} {p} holds Python objects beyond tensors and plain values; snowlane loads only "
                             f"plain weights files, so it is refused (it may run code when unpickled)") from None
        raise ValueError(f"{what} {p} is not a PyTorch weights file") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, AttributeError, IndexError, TypeError):
        raise ValueError(f"{what} {p} is not a PyTorch weights file (truncated or corrupt)") from None


def read_json(path, what: str = "file"):
    """A JSON document, or a ValueError naming the file (missing, folder, empty, not UTF-8, not JSON)."""
    p = _check_file(path, what)
    try:
        return json.loads(p.read_text())
    except UnicodeDecodeError:
        raise ValueError(f"{what} {p} is not a text file (binary data)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {p} is not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None


def state_dict_error(e: Exception) -> str:
    """The informative line of a ``load_state_dict`` error (torch's first line only names the module)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    useful = [ln for ln in lines if ln.startswith(("size mismatch", "Missing key", "Unexpected key"))]
    return (useful or lines or [type(e).__name__])[0].rstrip(".")[:300]
